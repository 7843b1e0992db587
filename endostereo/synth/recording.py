"""Write a synthetic recording: a VIDEO_DIR as users have them, plus exact ground truth.

OUT_DIR/
    left.mp4, right.mp4 | rgb.mp4 (top-bottom) | stereo.mp4 (side-by-side) | left/, right/ (PNG)
    endoscope_calibration.yaml      SCARED layout (M1 D1 M2 D2 R T), mm
    endostereo.yaml                 manifest: layout, files, calibration, fps, how it was made
    ground_truth/                   see docs/synthetic.md
"""
from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import yaml
from tqdm import tqdm

from endostereo.calibration import formats, writing
from endostereo.errors import InputError
from endostereo.io.exr import write_exr
from endostereo.io.images import write_rgb
from endostereo.synth.endowrist import INSTRUMENT_STYLES
from endostereo.synth.meshes import Mesh
from endostereo.synth.motion import MOTIONS
from endostereo.synth.sensor import Effects
from endostereo.synth.raycast import Hits
from endostereo.synth.shading import surface
from endostereo.synth.layouts import DATASET_LAYOUTS, convert
from endostereo.synth.world import FAMILIES, World, build_world

#: Layouts of a VIDEO_DIR, then the public datasets' own (:mod:`endostereo.synth.layouts`).
LAYOUTS: tuple[str, ...] = ("separate", "top-bottom", "side-by-side", "images", *DATASET_LAYOUTS)
VIDEO_NAMES = {"separate": ("left.mp4", "right.mp4"), "top-bottom": ("rgb.mp4",), "side-by-side": ("stereo.mp4",)}
GROUND_TRUTH = "ground_truth"
#: Largest breathing amplitude ``--deform`` accepts, mm (real breathing moves the tissue by 2-15 mm).
MAX_DEFORM_MM = 20.0


@dataclass(frozen=True)
class SynthConfig:
    """What ``endostereo synth`` makes.

    Attributes:
        size: (width, height) px of each view; both even (video encoders need it), at least 64 x 48.
        frames: number of stereo frames.
        seed: the seed; equal configs give identical output.
        fps: frame rate, frames per second (sets how fast things move per frame).
        layout: one of :data:`LAYOUTS`.
        motion: camera motion, one of :data:`endostereo.synth.motion.MOTIONS`.
        instruments, organs: counts; None draws them from the seed.
        effects: photometric effects.
        codec: FourCC of the videos (OpenCV VideoWriter), e.g. "mp4v".
        threads: CPU threads for rendering.
        deform_mm: breathing amplitude, mm: the most any tissue point moves by breathing (period
            3-6 s from the seed); 0 = tissue at rest (unless instruments move and dent it).
        instrument_motion: instruments go through enter / sweep / grasp / retract cycles and dent
            the tissue they grasp; False: they hover and wobble.
        family: the scene family, one of :data:`endostereo.synth.world.FAMILIES`: "default" (the
            training renderer) or "heldout" (a report set rendered unlike it; never for training).
        instrument_style: how the instruments look, one of
            :data:`endostereo.synth.endowrist.INSTRUMENT_STYLES` (default "grasper").
    """

    size: tuple[int, int] = (320, 256)
    frames: int = 8
    seed: int = 0
    fps: float = 25.0
    layout: str = "separate"
    motion: str = "handheld"
    instruments: int | None = None
    organs: int | None = None
    effects: Effects = field(default_factory=Effects)
    codec: str = "mp4v"
    threads: int = 1
    deform_mm: float = 0.0
    instrument_motion: bool = False
    family: str = "default"
    instrument_style: str = "grasper"

    @property
    def tissue_moves(self) -> bool:
        """Whether the tissue surface changes over time (per-frame meshes are written)."""
        return self.deform_mm > 0 or self.instrument_motion

    def __post_init__(self) -> None:
        w, h = self.size
        if w < 64 or h < 48 or w % 2 or h % 2:
            raise InputError(f"--size must be even and at least 64x48 px, got {w}x{h}")
        if self.frames < 1:
            raise InputError(f"--frames must be at least 1, got {self.frames}")
        if not self.fps > 0:
            raise InputError(f"--fps must be positive, got {self.fps}")
        if self.family not in FAMILIES:
            raise InputError(f"unknown --family {self.family!r}; choose one of {', '.join(FAMILIES)}")
        if self.instrument_style not in INSTRUMENT_STYLES:
            raise InputError(f"unknown --instrument-style {self.instrument_style!r}; choose one of "
                             f"{', '.join(INSTRUMENT_STYLES)}")
        if self.family != "default" and self.instrument_style != "grasper":
            raise InputError(f"--instrument-style {self.instrument_style} needs --family default (the {self.family} "
                             "family has graspers only)")
        if self.layout not in LAYOUTS:
            raise InputError(f"unknown layout {self.layout!r}; choose one of {', '.join(LAYOUTS)}")
        if self.motion not in MOTIONS:
            raise InputError(f"unknown motion {self.motion!r}; choose one of {', '.join(MOTIONS)}")
        if len(self.codec) != 4:
            raise InputError(f"--codec must be a four-character code such as mp4v, got {self.codec!r}")
        for name in ("instruments", "organs"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise InputError(f"--{name} must be >= 0")
        if not 0 <= self.deform_mm <= MAX_DEFORM_MM:
            raise InputError(f"--deform is the breathing amplitude in mm, 0 to {MAX_DEFORM_MM:g} "
                             f"(real breathing: 2-15 mm), got {self.deform_mm:g}")
        e = self.effects
        if e.specular < 0 or e.noise < 0 or not 0 <= e.smoke <= 1 or e.blur_px < 0:
            raise InputError("effects out of range: specular, noise and blur must be >= 0, smoke in [0, 1]")


class _Frames:
    """Where the raw frames go: video writers or PNG folders, per layout."""

    def __init__(self, out_dir: Path, config: SynthConfig) -> None:
        self.out_dir, self.layout = out_dir, config.layout
        w, h = config.size
        self.writers: list[cv2.VideoWriter] = []
        if config.layout == "images":
            return
        frame_size = {"separate": (w, h), "top-bottom": (w, 2 * h), "side-by-side": (2 * w, h)}[config.layout]
        fourcc = cv2.VideoWriter_fourcc(*config.codec)
        for name in VIDEO_NAMES[config.layout]:
            writer = cv2.VideoWriter(str(out_dir / name), fourcc, float(config.fps), frame_size)
            if not writer.isOpened():
                raise InputError(f"{out_dir / name}: OpenCV cannot write video with codec {config.codec!r}")
            self.writers.append(writer)

    def add(self, index: int, left: np.ndarray, right: np.ndarray) -> None:
        if self.layout == "images":
            write_rgb(self.out_dir / "left" / f"{index:06d}.png", left)
            write_rgb(self.out_dir / "right" / f"{index:06d}.png", right)
            return
        bgr = [cv2.cvtColor(x, cv2.COLOR_RGB2BGR) for x in (left, right)]
        if self.layout == "separate":
            self.writers[0].write(bgr[0])
            self.writers[1].write(bgr[1])
        else:
            self.writers[0].write(np.vstack(bgr) if self.layout == "top-bottom" else np.hstack(bgr))

    def close(self) -> None:
        for writer in self.writers:
            writer.release()


def _manifest(config: SynthConfig) -> dict:
    files: dict = {"layout": config.layout}
    if config.layout == "separate":
        files.update(left="left.mp4", right="right.mp4")
    elif config.layout == "images":
        files.update(left="left", right="right")
    else:
        files.update(video=VIDEO_NAMES[config.layout][0])
    w, h = config.size
    synthetic = {
        "generator": "endostereo synth",
        "seed": config.seed, "frames": config.frames, "size": f"{w}x{h}", "motion": config.motion,
        "instruments": config.instruments, "organs": config.organs, "codec": config.codec,
        "effects": asdict(config.effects),
    }
    # The moving-scene keys only when used, so a still recording's manifest stays as it was for a seed.
    if config.deform_mm > 0:
        synthetic["deform_mm"] = float(config.deform_mm)
    if config.instrument_motion:
        synthetic["instrument_motion"] = True
    if config.family != "default":
        synthetic["family"] = config.family
    if config.instrument_style != "grasper":
        synthetic["instrument_style"] = config.instrument_style
    return {
        **files,
        "calibration": formats.SCARED_NAME,
        "fps": float(config.fps),
        "ground_truth": GROUND_TRUTH,
        "synthetic": synthetic,
    }


def _write_mesh(path: Path, world: World, mesh: Mesh) -> None:
    """The tissue ``mesh`` (world frame, mm) as PLY, with vertex normals and its albedo as vertex
    colours (sRGB), the texture taken at the rest positions of the vertices."""
    material = np.zeros(len(mesh.vertices), np.int16)
    for k in range(3):
        material[mesh.triangles[:, k]] = mesh.material
    rest = None if mesh is world.scene.tissue else world.scene.tissue.vertices
    verts = Hits(np.zeros(len(mesh.vertices), np.float32), mesh.vertices, mesh.normals, material, rest)
    spacing = np.full(len(mesh.vertices), 1.0, np.float32)  # ~ vertex spacing: no sub-mm texture
    appearance = world.scene.appearance
    if appearance is not None:
        albedo = appearance.albedo(mesh.vertices if rest is None else rest, material, spacing)
    else:
        albedo = surface(verts, slice(None), world.scene.materials, world.scene.noise, spacing).albedo
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices.astype(np.float64)),
                                       o3d.utility.Vector3iVector(mesh.triangles))
    legacy.vertex_normals = o3d.utility.Vector3dVector(mesh.normals.astype(np.float64))
    legacy.vertex_colors = o3d.utility.Vector3dVector(np.clip(albedo, 0, 1).astype(np.float64) ** (1 / 2.2))
    if not o3d.io.write_triangle_mesh(str(path), legacy, write_ascii=False):
        raise OSError(f"cannot write {path}")


def write_surface_ply(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """A bare binary PLY: float32 vertex positions (mm) and triangles, nothing else (small)."""
    vertices = np.ascontiguousarray(vertices, "<f4")
    faces = np.empty(len(triangles), [("n", "u1"), ("v", "<i4", 3)])
    faces["n"], faces["v"] = 3, triangles
    header = (f"ply\nformat binary_little_endian 1.0\ncomment endostereo synth, world frame, mm\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    path.write_bytes(header.encode("ascii") + vertices.tobytes() + faces.tobytes())


def _write_poses(path: Path, poses: np.ndarray, times_s: np.ndarray) -> None:
    lines = ["# endostereo synth camera poses: world_from_cam of the raw left camera (calibration camera 1)",
             "# world = frame 0's raw left camera; units mm; one line per frame:",
             "# frame time_s m00 m01 m02 m03 m10 m11 m12 m13 m20 m21 m22 m23 m30 m31 m32 m33 (row-major 4x4)"]
    for i, (pose, t) in enumerate(zip(poses, times_s)):
        lines.append(f"{i} {t:.6f} " + " ".join(f"{v:.9g}" for v in pose.ravel()))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


@dataclass(frozen=True)
class RecordingSummary:
    """What :func:`write_recording` made: the folder, the rig, the ranges of the ground truth."""

    out_dir: Path
    baseline_mm: float
    focal_px: float
    disparity_px: tuple[float, float]
    depth_mm: tuple[float, float]


def _clear_previous(out_dir: Path) -> None:
    """Remove what an earlier run wrote (our names only; other files stay)."""
    for name in ("left.mp4", "right.mp4", "rgb.mp4", "stereo.mp4", formats.SCARED_NAME, "endostereo.yaml"):
        (out_dir / name).unlink(missing_ok=True)
    for side in ("left", "right"):
        folder = out_dir / side
        if folder.is_dir():
            for png in folder.glob("[0-9][0-9][0-9][0-9][0-9][0-9].png"):
                png.unlink()
            if not any(folder.iterdir()):
                folder.rmdir()
    shutil.rmtree(out_dir / GROUND_TRUTH, ignore_errors=True)


def write_recording(out_dir: str | Path, config: SynthConfig = SynthConfig(), progress: bool = True,
                    overwrite: bool = False) -> RecordingSummary:
    """Render ``config.frames`` stereo frames and write OUT_DIR (see the module docstring).

    Args:
        out_dir: the folder; created, or empty.
        config: what to make.
        progress: show a progress bar.
        overwrite: first remove what an earlier run wrote into ``out_dir`` (our file names only).
    Raises:
        InputError: a bad configuration, or ``out_dir`` is not empty (without ``overwrite``).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir} is a file; OUT_DIR must be a folder")
    if config.layout in DATASET_LAYOUTS:
        return _write_dataset_layout(out_dir, config, progress, overwrite)
    if out_dir.is_dir() and overwrite:
        _clear_previous(out_dir)
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise InputError(f"{out_dir} is not empty; choose a new folder or pass --overwrite (nothing was changed)")
    world = build_world(config.seed, config.size, config.motion, config.effects, config.instruments,
                        config.organs, config.threads, config.deform_mm, config.instrument_motion,
                        config.family, config.instrument_style)
    gt = out_dir / GROUND_TRUTH
    subs = ["disparity", "depth", "occlusion", "instrument", "depth_raw", "disparity_right", "occlusion_right"]
    subs += ["mesh"] * config.tissue_moves + ["instruments"] * bool(world.scene.instruments)
    for sub in subs:
        (gt / sub).mkdir(parents=True, exist_ok=True)
    writing.save(world.rig.calib, out_dir / formats.SCARED_NAME, format="scared")
    world.rig.rect.save(gt / "rectification.yaml")
    (out_dir / "endostereo.yaml").write_text(
        "# Synthetic recording written by `endostereo synth`; ground truth in ground_truth/ (docs/synthetic.md).\n"
        + yaml.safe_dump(_manifest(config), sort_keys=False), encoding="utf-8")

    times = np.arange(config.frames) / config.fps
    poses = world.poses(times)
    renderer = world.renderer
    frames = _Frames(out_dir, config)
    ranges = []  # per frame: (min, max) disparity px, (min, max) depth mm
    first_tissue = world.scene.tissue
    try:
        for i in tqdm(range(config.frames), desc="synth", unit="frame", disable=not progress):
            pose = poses[i]
            renderer.at(times[i])
            rng = world.sensor_rng(i)
            raw_left = renderer.cast("raw_left", pose)
            raw_right = renderer.cast("raw_right", pose)
            frames.add(i, renderer.image(raw_left, pose, rng)[0], renderer.image(raw_right, pose, rng)[0])
            truth = world.rectified_truth(pose)[2]
            ranges.append([np.nanmin(truth.disparity_px), np.nanmax(truth.disparity_px),
                           np.nanmin(truth.depth_mm), np.nanmax(truth.depth_mm)])
            name = f"{i:06d}"
            write_exr(gt / "disparity" / f"{name}.exr", truth.disparity_px)
            write_exr(gt / "depth" / f"{name}.exr", truth.depth_mm)
            write_exr(gt / "depth_raw" / f"{name}.exr", raw_left.depth_mm)
            write_exr(gt / "disparity_right" / f"{name}.exr", truth.disparity_right_px)
            write_rgb(gt / "occlusion" / f"{name}.png", truth.occlusion)
            write_rgb(gt / "occlusion_right" / f"{name}.png", truth.occlusion_right)
            write_rgb(gt / "instrument" / f"{name}.png", truth.instrument.astype(np.uint8) * 255)
            if config.tissue_moves:
                write_surface_ply(gt / "mesh" / f"{name}.ply", renderer.tissue.vertices, renderer.tissue.triangles)
                first_tissue = renderer.tissue if i == 0 else first_tissue
            tools = world.scene.instruments_mesh(times[i])
            if tools is not None:
                write_surface_ply(gt / "instruments" / f"{name}.ply", tools.vertices, tools.triangles)
    finally:
        frames.close()
    _write_poses(gt / "poses.txt", poses, times)
    _write_mesh(gt / "mesh.ply", world, first_tissue)
    lo, hi = np.min(ranges, axis=0), np.max(ranges, axis=0)
    return RecordingSummary(out_dir, world.rig.rect.baseline_mm, world.rig.rect.focal_px,
                            (float(lo[0]), float(hi[1])), (float(lo[2]), float(hi[3])))


def _write_dataset_layout(out_dir: Path, config: SynthConfig, progress: bool, overwrite: bool) -> RecordingSummary:
    """A dataset layout: render lossless PNG frames into a hidden folder beside OUT_DIR, lay them
    out as the dataset does in a second one, then move that tree into OUT_DIR. ``overwrite``
    replaces only the names the tree holds (other files stay); the hidden folders are removed
    whatever happens, and OUT_DIR is not touched before the new tree is complete."""
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise InputError(f"{out_dir} is not empty; choose a new folder or pass --overwrite (nothing was changed)")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    rendered = out_dir.parent / f".{out_dir.name}.rendering"
    tree = out_dir.parent / f".{out_dir.name}.tree"
    for folder in (rendered, tree):
        shutil.rmtree(folder, ignore_errors=True)
    try:
        summary = write_recording(rendered, replace(config, layout="images"), progress=progress)
        tree.mkdir()
        convert(config.layout, rendered, tree, config.fps)
        shutil.move(str(rendered / GROUND_TRUTH), str(tree / GROUND_TRUTH))
        out_dir.mkdir(parents=True, exist_ok=True)
        for entry in sorted(tree.iterdir()):
            target = out_dir / entry.name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            elif target.exists() or target.is_symlink():
                target.unlink()
            shutil.move(str(entry), str(target))
    finally:
        for folder in (rendered, tree):
            shutil.rmtree(folder, ignore_errors=True)
    return RecordingSummary(out_dir, summary.baseline_mm, summary.focal_px, summary.disparity_px, summary.depth_mm)
