"""``reconstruct --instrument-masks``: masks from a folder and from the shipped segmenter reach
OUT/instrument/, never the depth maps or the mesh, and the Rerun recording as a segmentation layer."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import rerun as rr
import yaml

from endostereo.cli import main
from endostereo.io.exr import read_exr
from endostereo.io.ply import read_mesh_ply
from endostereo.pipeline import ReconstructSettings, reconstruct
from endostereo.synth.recording import SynthConfig, write_recording
from tests.test_rerun_sink import frame_values

FRAMES = 3
SIZE = (320, 256)


@pytest.fixture(scope="module")
def case(tmp_path_factory) -> Path:
    """Two instruments in view, a still camera."""
    folder = tmp_path_factory.mktemp("instruments") / "case"
    write_recording(folder, SynthConfig(size=SIZE, frames=FRAMES, seed=41, motion="static", instruments=2),
                    progress=False)
    return folder


@pytest.fixture(scope="module")
def box_masks(case) -> Path:
    """A user's mask folder: a 60 x 40 px box in every raw left frame, EndoVis-style names."""
    folder = case / "my_masks"
    folder.mkdir()
    mask = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    mask[100:140, 120:180] = 1  # label values, not 255: any non-zero value is instrument
    for i in range(FRAMES):
        assert cv2.imwrite(str(folder / f"frame{i:03d}.png"), mask)
    return folder


def _run(case: Path, name: str, **settings) -> Path:
    out = case / name
    reconstruct(case, out, ReconstructSettings.load(case, matcher="sgbm", progress=False, **settings))
    return out


def test_folder_masks_are_rectified_written_and_never_fused(case, box_masks):
    out = _run(case, "run-folder", instrument_masks=str(box_masks), instrument_margin_px=2)
    plain = _run(case, "run-off", instrument_masks="off")
    report = json.loads((out / "report.json").read_text())
    assert report["instruments"]["source"] == "folder" and report["instruments"]["masks"] == FRAMES
    assert report["outputs"]["instrument"] == "instrument/NNNNNN.png"
    assert "instrument" not in json.loads((plain / "report.json").read_text())["outputs"]
    assert not (plain / "instrument").exists()
    for i in range(FRAMES):
        mask = cv2.imread(str(out / "instrument" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        # Rectification moves and bends the box a little, it does not resize it much.
        assert 0.8 * 2400 < mask.sum() < 1.2 * 2400
        ys, xs = np.nonzero(mask)
        assert abs(xs.mean() - 150) < 12 and abs(ys.mean() - 120) < 12
        depth = read_exr(out / "depth" / f"{i:06d}.exr")
        assert not np.isfinite(depth[mask]).any()
        # The margin goes too: 2 px around the mask, measured with OpenCV's distance transform.
        distance = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
        assert not np.isfinite(depth[(distance > 0) & (distance <= 1.9)]).any()
        # Without masks SGBM matches most of the box: the masks, not the matcher, emptied it.
        assert np.isfinite(read_exr(plain / "depth" / f"{i:06d}.exr")[mask]).mean() > 0.5
    # Nothing of the mesh lies in front of the box: project the mesh into the first camera.
    rect = yaml.safe_load((out / "rectification.yaml").read_text())
    K, R1 = np.asarray(rect["P1"], float)[:3, :3], np.asarray(rect["R1"], float)
    box = cv2.imread(str(out / "instrument" / "000000.png"), cv2.IMREAD_GRAYSCALE) > 0
    inside = {}
    for name, run in (("masked", out), ("plain", plain)):
        vertices = read_mesh_ply(run / "mesh.ply").vertices.astype(float) @ R1.T  # raw left -> rectified left
        u, v = (vertices @ K.T)[:, :2].T / vertices[:, 2]
        ok = (u >= 0) & (v >= 0) & (u < SIZE[0] - 0.5) & (v < SIZE[1] - 0.5)
        inside[name] = int(box[np.rint(v[ok]).astype(int), np.rint(u[ok]).astype(int)].sum())
    assert inside["plain"] > 200 and inside["masked"] < 0.05 * inside["plain"], inside


def test_folder_masks_that_do_not_fit_fail_before_any_frame(case, tmp_path):
    masks = tmp_path / "masks"
    masks.mkdir()
    assert cv2.imwrite(str(masks / "000000.png"), np.zeros((10, 10), np.uint8))
    code = main(["reconstruct", str(case), "--out", str(tmp_path / "out"), "--matcher", "sgbm", "--quiet",
                 "--instrument-masks", str(masks)])
    assert code == 2 and not (tmp_path / "out" / "depth").exists()
    for i in (1, 2):
        assert cv2.imwrite(str(masks / f"{i:06d}.png"), np.zeros((10, 10), np.uint8))
    code = main(["reconstruct", str(case), "--out", str(tmp_path / "out"), "--matcher", "sgbm", "--quiet",
                 "--instrument-masks", str(masks)])
    assert code == 2 and not (tmp_path / "out" / "depth").exists()


def test_auto_masks_find_the_instruments_and_reach_rerun(case):
    out = _run(case, "run-auto")
    report = json.loads((out / "report.json").read_text())
    assert report["settings"]["instruments"]["instrument_masks"] == "auto" and report["instruments"]["source"] == "auto"
    assert "instruments" in report["timing"]["stages"]
    scores = []
    for i in range(FRAMES):
        mask = cv2.imread(str(out / "instrument" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        truth = cv2.imread(str(case / "ground_truth" / "instrument" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        assert truth.mean() > 0.02  # the instruments are in view
        scores.append(np.logical_and(mask, truth).sum() / np.logical_or(mask, truth).sum())
        assert not np.isfinite(read_exr(out / "depth" / f"{i:06d}.exr")[mask]).any()
    # Measured 0.72 on this small recording (0.90-0.97 on the 640 x 512 held-out ones of
    # benchmarks/instruments.py); an untrained network scores about 0.1.
    assert np.mean(scores) > 0.6, scores
    store = rr.chunk.RrdReader(out / "recording.rrd").store()
    entity = "/world/camera/left/instrument"
    assert frame_values(store, entity) == list(range(FRAMES))
    archetypes = {a.rsplit(".", 1)[-1] for a in store.schema().archetypes()}
    assert "SegmentationImage" in archetypes and "AnnotationContext" in archetypes


def test_the_colour_prior_runs_through_reconstruct_and_is_recorded(case):
    out = _run(case, "run-colour", instrument_prior="saturation+regions+colour")
    report = json.loads((out / "report.json").read_text())
    assert report["settings"]["instruments"]["instrument_prior"] == "saturation+regions+colour"
    scores = []
    for i in range(FRAMES):
        mask = cv2.imread(str(out / "instrument" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        truth = cv2.imread(str(case / "ground_truth" / "instrument" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        scores.append(np.logical_and(mask, truth).sum() / np.logical_or(mask, truth).sum())
        assert not np.isfinite(read_exr(out / "depth" / f"{i:06d}.exr")[mask]).any()
    assert np.mean(scores) > 0.6, scores  # the bar of the default prior's run above


def test_resume_reads_the_masks_back(case, box_masks):
    out = case / "run-resume"
    settings = dict(instrument_masks=str(box_masks), rerun="save")
    _run(case, out.name, end=2, **settings)
    first = cv2.imread(str(out / "instrument" / "000001.png"), cv2.IMREAD_GRAYSCALE)
    _run(case, out.name, resume=True, **settings)
    assert np.array_equal(cv2.imread(str(out / "instrument" / "000001.png"), cv2.IMREAD_GRAYSCALE), first)
    store = rr.chunk.RrdReader(out / "recording.rrd").store()
    # Replayed frames (0, 1) are logged again with their masks read back, frame 2 is new.
    assert frame_values(store, "/world/camera/left/instrument") == list(range(FRAMES))


def test_a_run_with_masks_off_resumes_only_with_masks_off(case):
    out = _run(case, "run-masks-off", end=2, instrument_masks="off")
    report = json.loads((out / "report.json").read_text())
    report["status"] = "interrupted"
    (out / "report.json").write_text(json.dumps(report))
    with pytest.raises(Exception, match=r"--instrument-masks: 'off' -> 'auto'"):
        _run(case, out.name, resume=True)
    summary = reconstruct(case, out, ReconstructSettings.load(case, matcher="sgbm", progress=False, resume=True,
                                                               instrument_masks="off"))
    assert summary.report["status"] == "complete" and summary.report["frames"]["done_before"] == 2


def test_manifest_off_means_no_masks(case, tmp_path):
    (case / "endostereo.yaml").rename(tmp_path / "kept.yaml")
    try:
        manifest = yaml.safe_load((tmp_path / "kept.yaml").read_text())
        (case / "endostereo.yaml").write_text(yaml.safe_dump(manifest) + "reconstruct:\n  instrument_masks: off\n")
        assert ReconstructSettings.load(case).instruments.instrument_masks == "off"
    finally:
        (tmp_path / "kept.yaml").replace(case / "endostereo.yaml")


def test_tissue_reference_points_leave_the_instruments_out(case):
    from endostereo.mesh_eval import distances_to_surface, synthetic_reference_points

    everything = synthetic_reference_points(case, [0], step=1)
    tissue = synthetic_reference_points(case, [0], step=1, tissue_only=True)
    instruments = read_mesh_ply(case / "ground_truth" / "instruments" / "000000.ply")
    on_instrument = distances_to_surface(everything, instruments) < 0.05
    assert on_instrument.mean() > 0.02  # the instruments are in view
    assert len(tissue) == pytest.approx(len(everything) - on_instrument.sum(), rel=0.02)
    assert (distances_to_surface(tissue, instruments) < 0.05).mean() < 0.001


def test_masks_that_drop_to_nothing_after_frames_with_instruments_are_flagged():
    from endostereo.instruments.dropout import MaskDropouts

    watch = MaskDropouts()
    flags = [watch.see(i, share) for i, share in enumerate([0.05, 0.06, 0.0, 0.0, 0.02, 0.0, 0.005, 0.0])]
    # Frame 2 follows two frames with instruments; 5 follows one; 7 follows a frame under 1 %.
    assert flags == [False, False, True, False, False, False, False, False]
    assert watch.describe() == {"masked_share": {"mean": 0.0169, "min": 0.0, "max": 0.06}, "dropouts": [2]}


def test_a_run_reports_each_frames_masked_share_and_flags_a_dropout(tmp_path, caplog):
    import json

    import numpy as np

    from endostereo.io.images import write_rgb
    from endostereo.pipeline import ReconstructSettings, reconstruct
    from endostereo.synth.recording import SynthConfig, write_recording

    case = tmp_path / "case"
    write_recording(case, SynthConfig(size=(160, 128), frames=4, layout="images", motion="static"), progress=False)
    masks = tmp_path / "masks"
    for i, value in enumerate((255, 255, 255, 0)):  # a whole view masked, then nothing
        write_rgb(masks / f"{i:06d}.png", np.full((128, 160), value, np.uint8))
    settings = ReconstructSettings.from_values(matcher="sgbm", instrument_masks=str(masks), rerun="off",
                                               progress=False, poses="static")
    with caplog.at_level("WARNING", logger="endostereo.pipeline"):
        report = reconstruct(case, tmp_path / "out", settings).report
    assert report["instruments"]["dropouts"] == [3]
    assert report["instruments"]["masked_share"]["max"] == 1.0 and report["instruments"]["masked_share"]["min"] == 0.0
    assert "frame 3: the instrument masks dropped to nothing" in caplog.text
    lines = [json.loads(line) for line in (tmp_path / "out" / "frames.jsonl").read_text().splitlines()]
    assert [round(line["instrument_share"], 3) for line in lines if line.get("status") == "done"] == [1.0, 1.0, 1.0, 0.0]
