"""VIDEO_DIR layouts, manifest, frame ranges and the errors of bad input (endostereo.io)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from endostereo.calibration import writing
from endostereo.calibration.model import StereoCalibration
from endostereo.errors import InputError
from endostereo.io.images import read_rgb, to_rgb, write_rgb
from endostereo.io.video_dir import (
    FrameRange, Manifest, SkippedFrame, StereoFrame, natural_key, open_video_dir,
)

W, H = 96, 64


def frame_pair(index: int) -> tuple[np.ndarray, np.ndarray]:
    """An RGB pair whose frame number can be read back from its mean grey level (index * 20 + 20)."""
    left = np.zeros((H, W, 3), np.uint8)
    left[:] = (index * 20 + 20, 60, 200)
    right = left.copy()
    right[:, :, 1] = 120
    return left, right


def frame_number(rgb: np.ndarray) -> int:
    return int(round((float(rgb[..., 0].mean()) - 20) / 20))


def write_video(path: Path, frames: list[np.ndarray], fourcc: str = "MJPG", fps: float = 10.0) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def save_calibration(folder: Path, size: tuple[int, int] = (W, H), fmt: str = "scared") -> Path:
    w, h = size
    f = 0.9 * w
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    calib = StereoCalibration((w, h), K, np.zeros(5), K, np.zeros(5), np.eye(3), np.array([-4.0, 0, 0]))
    path = writing.save(calib, folder / ("endoscope_calibration.yaml" if fmt == "scared" else "calibration.yaml"), fmt)
    if fmt == "scared":  # SCARED files carry no image size: drop what save() adds
        text = "\n".join(l for l in path.read_text().splitlines() if not l.startswith(("image_width", "image_height")))
        path.write_text(text + "\n")
    return path


def make_separate(folder: Path, n: int = 5, n_right: int | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    pairs = [frame_pair(i) for i in range(max(n, n_right or n))]
    write_video(folder / "left.avi", [p[0] for p in pairs[:n]])
    write_video(folder / "right.avi", [p[1] for p in pairs[: n_right or n]])
    save_calibration(folder)
    return folder


def test_separate_videos_frames_and_times(tmp_path):
    src = open_video_dir(make_separate(tmp_path / "case"))
    assert src.layout == "separate" and src.image_size == (W, H) and src.frame_count == 5
    assert src.fps == pytest.approx(10.0) and src.fps_source == "container"
    frames = list(src.frames())
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert all(isinstance(f, StereoFrame) for f in frames)
    assert [frame_number(f.left) for f in frames] == [0, 1, 2, 3, 4]
    assert frames[3].time_s == pytest.approx(0.3)
    assert frames[0].left.dtype == np.uint8 and frames[0].left.shape == (H, W, 3)
    assert abs(float(frames[0].right[..., 1].mean()) - 120) < 4  # right view is the right file, RGB order


def test_start_end_every_select_the_right_frames(tmp_path):
    src = open_video_dir(make_separate(tmp_path / "case", n=8))
    frames = list(src.frames(FrameRange(start=1, end=7, every=2)))
    assert [f.index for f in frames] == [1, 3, 5]
    assert [frame_number(f.left) for f in frames] == [1, 3, 5]
    assert FrameRange(2, None, 3).indices(8) == range(2, 8, 3)
    with pytest.raises(InputError, match="--end"):
        FrameRange(5, 5)
    with pytest.raises(InputError, match="--every"):
        FrameRange(0, None, 0)


@pytest.mark.parametrize("layout", ["top-bottom", "side-by-side"])
def test_stacked_video_layouts(tmp_path, layout):
    folder = tmp_path / layout
    folder.mkdir()
    pairs = [frame_pair(i) for i in range(3)]
    stack = np.vstack if layout == "top-bottom" else np.hstack
    name = "rgb.mp4" if layout == "top-bottom" else "stereo.avi"
    write_video(folder / name, [stack(p) for p in pairs], fourcc="mp4v" if name.endswith("mp4") else "MJPG")
    save_calibration(folder)
    src = open_video_dir(folder)  # detected from the shape
    assert src.layout == layout and src.image_size == (W, H) and src.frame_count == 3
    frame = list(src.frames())[2]
    assert frame_number(frame.left) == 2
    assert abs(float(frame.left[..., 1].mean()) - 60) < 6 and abs(float(frame.right[..., 1].mean()) - 120) < 6


def test_ambiguous_stacked_video_asks_for_the_layout(tmp_path):
    folder = tmp_path / "c"
    folder.mkdir()
    write_video(folder / "video.avi", [np.zeros((64, 100, 3), np.uint8)] * 2)
    with pytest.raises(InputError, match="--layout top-bottom or --layout side-by-side"):
        open_video_dir(folder)
    assert open_video_dir(folder, layout="side-by-side").image_size == (50, 64)


def test_image_sequences_16bit_rgba_and_natural_order(tmp_path):
    folder = tmp_path / "seq"
    for i in (1, 2, 10):  # natural order: 1, 2, 10 (not 1, 10, 2)
        left, right = frame_pair(i)
        for side, img in (("left", left), ("right", right)):
            rgba16 = np.dstack([img.astype(np.uint16) * 257, np.full((H, W), 65535, np.uint16)])
            (folder / side).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(folder / side / f"frame{i}.png"), cv2.cvtColor(rgba16, cv2.COLOR_RGBA2BGRA))
    src = open_video_dir(folder)
    assert src.layout == "images" and src.frame_count == 3 and src.fps_source == "assumed"
    frames = list(src.frames())
    assert [frame_number(f.left) for f in frames] == [1, 2, 10]
    assert frames[0].left.dtype == np.uint8 and frames[0].left.shape == (H, W, 3)
    kept = list(open_video_dir(folder, keep_16bit=True).frames())[0]
    assert kept.left.dtype == np.uint16 and int(kept.left[0, 0, 0]) == (1 * 20 + 20) * 257
    assert natural_key("frame10.png") > natural_key("frame2.png")


def test_single_pair_and_rgba_png(tmp_path):
    folder = tmp_path / "pair"
    folder.mkdir()
    left, right = frame_pair(4)
    cv2.imwrite(str(folder / "left.png"), cv2.cvtColor(np.dstack([left, np.full((H, W), 255, np.uint8)]), cv2.COLOR_RGBA2BGRA))
    write_rgb(folder / "right.png", right)
    src = open_video_dir(folder)
    assert src.layout == "pair" and src.frame_count == 1
    (frame,) = list(src.frames())
    assert frame_number(frame.left) == 4 and frame.left.shape == (H, W, 3)


def test_manifest_names_files_fps_and_settings(tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    pairs = [frame_pair(i) for i in range(2)]
    write_video(folder / "cam_a.avi", [p[0] for p in pairs])
    write_video(folder / "cam_b.avi", [p[1] for p in pairs])
    (folder / "endostereo.yaml").write_text(yaml.safe_dump({
        "layout": "separate", "left": "cam_a.avi", "right": "cam_b.avi", "fps": 50, "start": 1,
        "reconstruct": {"voxel_size_mm": 0.25}, "synthetic": {"anything": "ignored"},
    }))
    manifest = Manifest.load(folder)
    assert manifest.fps == 50.0 and manifest.start == 1 and manifest.reconstruct == {"voxel_size_mm": 0.25}
    src = open_video_dir(folder)
    assert src.fps == 50.0 and src.fps_source == "given" and [p.name for p in src.files] == ["cam_a.avi", "cam_b.avi"]
    (folder / "endostereo.yaml").write_text("fps: fast\n")
    with pytest.raises(InputError, match="fps must be a float"):
        Manifest.load(folder)


# -- errors -------------------------------------------------------------------------------
def test_unequal_frame_counts_name_both_files(tmp_path):
    with pytest.raises(InputError, match=r"unequal frame counts: .*left.avi has 5 frames, .*right.avi has 4"):
        open_video_dir(make_separate(tmp_path / "c", n=5, n_right=4))


def test_unequal_image_sequences_name_the_missing_file(tmp_path):
    folder = tmp_path / "seq"
    for side, count in (("left", 3), ("right", 2)):
        for i in range(count):
            write_rgb(folder / side / f"{i:06d}.png", frame_pair(i)[0])
    with pytest.raises(InputError, match=r"right lacks 000002.png"):
        open_video_dir(folder)


def test_unreadable_video_names_the_file(tmp_path):
    folder = make_separate(tmp_path / "c")
    (folder / "right.avi").write_bytes(b"this is not a video at all" * 50)
    with pytest.raises(InputError, match=r"right.avi: cannot be opened as a video"):
        open_video_dir(folder)


def test_no_recording_lists_what_was_found(tmp_path):
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(InputError, match=r"no stereo recording found \(found: notes.txt\)"):
        open_video_dir(tmp_path)


def _zero_jpeg(path: Path, frame: int) -> None:
    """Destroy the JPEG data of one frame of an MJPG AVI (its bytes become zeros)."""
    data = bytearray(path.read_bytes())
    starts = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]
    end = starts[frame + 1] if frame + 1 < len(starts) else len(data)
    data[starts[frame]:end - 16] = bytes(end - 16 - starts[frame])
    path.write_bytes(bytes(data))


def test_corrupt_video_frame_in_the_middle_is_reported_and_skipped(tmp_path):
    folder = make_separate(tmp_path / "c", n=5)
    _zero_jpeg(folder / "left.avi", 2)
    items = list(open_video_dir(folder).frames())
    assert [type(i).__name__ for i in items] == ["StereoFrame"] * 2 + ["SkippedFrame"] + ["StereoFrame"] * 2
    assert "left.avi: frame 2 cannot be decoded" in items[2].reason
    assert [frame_number(i.left) for i in items if isinstance(i, StereoFrame)] == [0, 1, 3, 4]


def test_corrupt_image_in_a_sequence_is_reported_and_skipped(tmp_path):
    folder = tmp_path / "seq"
    for i in range(3):
        for side, img in zip(("left", "right"), frame_pair(i)):
            write_rgb(folder / side / f"{i:06d}.png", img)
    (folder / "right" / "000001.png").write_bytes((folder / "right" / "000001.png").read_bytes()[:60])
    items = list(open_video_dir(folder).frames())
    assert isinstance(items[1], SkippedFrame) and "000001.png" in items[1].reason and "frame 1" in items[1].reason
    assert isinstance(items[0], StereoFrame) and isinstance(items[2], StereoFrame)


def test_to_rgb_conversions():
    grey = np.full((2, 3), 7, np.uint8)
    assert to_rgb(grey).shape == (2, 3, 3)
    bgr = np.zeros((2, 2, 3), np.uint8)
    bgr[..., 0] = 255  # blue in OpenCV order
    assert to_rgb(bgr)[0, 0].tolist() == [0, 0, 255]
    assert to_rgb(np.full((1, 1, 3), 65535, np.uint16))[0, 0].tolist() == [255, 255, 255]


def test_read_rgb_of_a_broken_file_names_it(tmp_path):
    bad = tmp_path / "x.png"
    bad.write_bytes(b"\x89PNG garbage")
    with pytest.raises(InputError, match="x.png: cannot be decoded"):
        read_rgb(bad)
