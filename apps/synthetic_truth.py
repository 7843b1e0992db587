#!/usr/bin/env python3
"""A reconstruction of a synthetic case reviewed against its exact ground truth.

Reads a case written by ``endostereo synth`` (its ``ground_truth/``) and a run of
``endostereo reconstruct`` on it (``depth/NNNNNN.exr`` and ``recording.rrd``) and writes one
recording: the whole run, plus per frame the true depth, the depth error of every kept pixel
and the outcome of every drop decision, plus the true surface (``ground_truth/mesh.ply``, static;
for moving tissue ``ground_truth/mesh/NNNNNN.ply`` at each frame, on the timeline). Prints a
per-frame table.

Drop outcomes (``ground_truth/occlusion``: 0 visible, 128 outside the right view, 255 occluded):
kept and visible (fine, not drawn), dropped but visible (yellow: lost), kept but not visible in
the right view (red: should have been dropped), dropped and not visible (cyan: right).

Instrument masks (when the run wrote ``instrument/NNNNNN.png``), against
``ground_truth/instrument``: masked instrument (blue: right), instrument left unmasked (red: it
reaches the mesh), tissue masked (yellow: lost); the table and a time series give the IoU.
"""
from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endostereo.errors import EndostereoError, InputError
from endostereo.io.exr import read_exr
from endostereo.results import Mesh
from endostereo.review import find_recording
from endostereo.sinks.rerun import RecordingWriter, frame_times, review_hints, truth_blueprint
from endostereo.sinks.rerun.encode import downsample
from endostereo.sinks.rerun.layout import LEFT, STATS, TRUTH, TRUTH_MESH

NO_TRUTH, KEPT_VISIBLE, DROPPED_VISIBLE, KEPT_HIDDEN, DROPPED_HIDDEN = range(5)
OUTCOME_CLASSES = [
    (NO_TRUTH, "no ground truth", (0, 0, 0, 0)),
    (KEPT_VISIBLE, "kept, visible", (0, 0, 0, 0)),
    (DROPPED_VISIBLE, "dropped but visible", (255, 220, 0, 255)),
    (KEPT_HIDDEN, "kept but not visible in the right view", (255, 30, 30, 255)),
    (DROPPED_HIDDEN, "dropped, not visible in the right view", (0, 220, 255, 255)),
]
INSTRUMENT_CLASSES = [
    (0, "tissue, kept", (0, 0, 0, 0)),
    (1, "instrument, masked", (40, 120, 255, 255)),
    (2, "instrument left unmasked", (255, 30, 30, 255)),
    (3, "tissue masked", (255, 220, 0, 255)),
]
#: The true surface's colour (grey, apart from the run's mesh).
TRUTH_MESH_COLOR = (160, 160, 170)
_INDEX = re.compile(r"^(\d{6})\.exr$")


def instrument_outcome(masked: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-pixel class of :data:`INSTRUMENT_CLASSES` and the IoU of ``masked`` against ``truth``."""
    outcome = np.zeros(masked.shape, np.uint8)
    outcome[masked & truth] = 1
    outcome[~masked & truth] = 2
    outcome[masked & ~truth] = 3
    union = np.count_nonzero(masked | truth)
    return outcome, (1.0 if union == 0 else np.count_nonzero(masked & truth) / union)

EPILOG = """\
examples:
  endostereo synth case/ --frames 8 --size 320x256
  endostereo reconstruct case/                       # writes case/endostereo/
  python apps/synthetic_truth.py case/               # writes case/endostereo/truth.rrd
  endostereo review case/endostereo/truth.rrd --web
"""


@dataclass(frozen=True)
class FrameTruth:
    """A frame's estimate judged against the truth (all H x W, rectified left view)."""

    true_depth_mm: np.ndarray
    error_mm: np.ndarray  # |estimate - truth| where kept and the truth has depth, else NaN
    outcome: np.ndarray  # uint8, one of the classes above

    def stats(self) -> dict[str, float]:
        errors = self.error_mm[np.isfinite(self.error_mm)]
        visible = np.isin(self.outcome, (KEPT_VISIBLE, DROPPED_VISIBLE))
        hidden = np.isin(self.outcome, (KEPT_HIDDEN, DROPPED_HIDDEN))
        share = lambda part, whole: float(np.count_nonzero(part)) / max(1, int(np.count_nonzero(whole)))  # noqa: E731
        return {
            "median_error_mm": float(np.median(errors)) if errors.size else float("nan"),
            "p95_error_mm": float(np.percentile(errors, 95)) if errors.size else float("nan"),
            "hidden_dropped": share(self.outcome == DROPPED_HIDDEN, hidden),
            "visible_dropped": share(self.outcome == DROPPED_VISIBLE, visible),
        }


def judge(estimate_mm: np.ndarray, true_depth_mm: np.ndarray, occlusion: np.ndarray) -> FrameTruth:
    """Compare an estimated depth map (NaN = dropped) with the truth and its occlusion map."""
    kept = np.isfinite(estimate_mm)
    has_truth = np.isfinite(true_depth_mm) & (true_depth_mm > 0)
    visible = has_truth & (occlusion == 0)
    hidden = has_truth & (occlusion != 0)
    outcome = np.full(kept.shape, NO_TRUTH, np.uint8)
    outcome[visible & kept] = KEPT_VISIBLE
    outcome[visible & ~kept] = DROPPED_VISIBLE
    outcome[hidden & kept] = KEPT_HIDDEN
    outcome[hidden & ~kept] = DROPPED_HIDDEN
    error = np.where(kept & has_truth, np.abs(estimate_mm - true_depth_mm), np.nan).astype(np.float32)
    return FrameTruth(true_depth_mm.astype(np.float32), error, outcome)


def _read_occlusion(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"cannot read the occlusion ground truth {path}")
    return image if image.ndim == 2 else image[..., 0]


def _read_mesh(path: Path) -> Mesh | None:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    if not mesh.has_triangles():
        return None
    mesh.compute_vertex_normals()
    return Mesh(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.int32),
                np.asarray(mesh.vertex_normals, np.float32), None)


def frames_of(run_dir: Path, truth_dir: Path) -> list[int]:
    """Frames with both an estimated and a true depth map."""
    done = {int(m.group(1)) for p in (run_dir / "depth").glob("*.exr") if (m := _INDEX.match(p.name))}
    return sorted(i for i in done if (truth_dir / "depth" / f"{i:06d}.exr").is_file())


def review_truth(case_dir: Path, run_dir: Path, out: Path, error_max_mm: float = 5.0) -> dict[int, dict[str, float]]:
    """Write ``out`` (the run plus its ground truth); returns the per-frame numbers."""
    truth_dir = case_dir / "ground_truth"
    if not truth_dir.is_dir():
        raise InputError(f"{case_dir} has no ground_truth/ folder; is it a case written by 'endostereo synth'?")
    recording = find_recording(run_dir)
    frames = frames_of(run_dir, truth_dir)
    if not frames:
        raise InputError(f"no frame has both {run_dir}/depth/NNNNNN.exr and {truth_dir}/depth/NNNNNN.exr")
    hints = review_hints(recording)
    factor = int(hints.get("review_factor", 1))
    # The run's depth colours, so true and estimated depth compare by eye.
    depth_range = (hints["depth_near_mm"], hints["depth_far_mm"]) if "depth_far_mm" in hints else None
    times = frame_times(recording)
    per_frame: dict[int, dict[str, float]] = {}
    first_true_depth = None
    with RecordingWriter(out, name=f"{case_dir.name}: run vs ground truth") as writer:
        writer.copy_run(recording)
        # Moving tissue has its true surface per frame in mesh/; mesh.ply is then only frame 0's.
        moving = (truth_dir / "mesh").is_dir()
        mesh = _read_mesh(truth_dir / "mesh.ply") if (truth_dir / "mesh.ply").is_file() and not moving else None
        if mesh is not None:
            writer.log_mesh(TRUTH_MESH, mesh, color=TRUTH_MESH_COLOR)
        for i in frames:
            name = f"{i:06d}"
            estimate = read_exr(run_dir / "depth" / f"{name}.exr")
            true_depth = read_exr(truth_dir / "depth" / f"{name}.exr")
            occlusion = _read_occlusion(truth_dir / "occlusion" / f"{name}.png")
            if estimate.shape != true_depth.shape or occlusion.shape != true_depth.shape:
                raise InputError(f"frame {name}: the run's depth is {estimate.shape[1]}x{estimate.shape[0]} px, "
                                 f"the ground truth {true_depth.shape[1]}x{true_depth.shape[0]} px")
            judged = judge(estimate, true_depth, occlusion)
            per_frame[i] = judged.stats()
            first_true_depth = true_depth if first_true_depth is None else first_true_depth
            writer.set_frame(i, times.get(i))
            frame_mesh = truth_dir / "mesh" / f"{name}.ply"
            if moving and frame_mesh.is_file() and (surface := _read_mesh(frame_mesh)) is not None:
                writer.log_mesh(TRUTH_MESH, surface, color=TRUTH_MESH_COLOR, static=False)
            writer.log_depth(f"{LEFT}/{TRUTH}/depth", downsample(judged.true_depth_mm, factor), depth_range)
            writer.log_colormap(f"{LEFT}/{TRUTH}/error", downsample(judged.error_mm, factor), error_max_mm)
            writer.log_classes(f"{LEFT}/{TRUTH}/outcome", downsample(judged.outcome, factor), OUTCOME_CLASSES)
            stats = per_frame[i]
            masked_path, true_path = run_dir / "instrument" / f"{name}.png", truth_dir / "instrument" / f"{name}.png"
            if masked_path.is_file() and true_path.is_file():
                masked = cv2.imread(str(masked_path), cv2.IMREAD_GRAYSCALE) > 0
                outcome, stats["instrument_iou"] = instrument_outcome(masked, cv2.imread(str(true_path), cv2.IMREAD_GRAYSCALE) > 0)
                writer.log_classes(f"{LEFT}/{TRUTH}/instruments", downsample(outcome, factor), INSTRUMENT_CLASSES)
                writer.log_scalar(f"{STATS}/{TRUTH}/instrument_iou", stats["instrument_iou"])
            for key in ("median_error_mm", "p95_error_mm"):
                if np.isfinite(stats[key]):
                    writer.log_scalar(f"{STATS}/{TRUTH}/error_mm/{key.split('_')[0]}", stats[key])
            for key in ("hidden_dropped", "visible_dropped"):
                writer.log_scalar(f"{STATS}/{TRUTH}/drops/{key}", stats[key])
        finite = first_true_depth[np.isfinite(first_true_depth)]
        writer.send_layout(truth_blueprint(float(np.median(finite)) if finite.size else None,
                                           hints.get("disparity_max_px"), error_max_mm))
    return per_frame


def format_table(per_frame: dict[int, dict[str, float]]) -> str:
    masks = any("instrument_iou" in s for s in per_frame.values())
    lines = ["frame  median |err| mm  p95 |err| mm  hidden dropped  visible dropped" + ("  instrument IoU" if masks else "")]
    for i, s in per_frame.items():
        iou = f"  {s['instrument_iou']:14.3f}" if "instrument_iou" in s else ""
        lines.append(f"{i:5d}  {s['median_error_mm']:15.3f}  {s['p95_error_mm']:12.3f}  "
                     f"{100 * s['hidden_dropped']:13.1f}%  {100 * s['visible_dropped']:14.1f}%" + iou)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="synthetic_truth.py",
        description="Review a reconstruction of a synthetic case against its ground truth: true depth, "
                    "per-frame depth error maps, the outcome of every drop decision, the true surface.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("case", type=Path, metavar="CASE_DIR", help="a case written by 'endostereo synth'")
    parser.add_argument("--run", type=Path, help="the run folder (default CASE_DIR/endostereo)")
    parser.add_argument("--out", type=Path, help="recording to write (default RUN/truth.rrd)")
    parser.add_argument("--error-max", type=float, default=5.0, metavar="MM",
                        help="top of the error colour scale, mm (default 5)")
    args = parser.parse_args(argv)
    run_dir = args.run or args.case / "endostereo"
    out = args.out or run_dir / "truth.rrd"
    try:
        per_frame = review_truth(args.case, run_dir, out, args.error_max)
    except EndostereoError as exc:
        print(f"synthetic_truth: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(per_frame))
    print(f"wrote {out}; view it with: endostereo review {out} [--web]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
