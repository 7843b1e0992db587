"""The calibration report: numbers a user can judge a calibration by, as JSON, text and a picture.

Keys (docs/calibration.md explains each): ``rms_px``, ``views`` (``name``, ``rms_px``, ``used``, ...),
``intrinsics`` (per camera, with ``std``), ``baseline``, ``rectification.vertical_error_px``
(``mean``, ``max``, ...), ``coverage``, ``warnings``.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from endostereo.calibration.boards import BoardSpec
from endostereo.calibration.model import StereoCalibration
from endostereo.calibration.rectify import DEFAULT_ALPHA, Rectification
from endostereo.calibration.solve import Solution

REPORT_FORMAT = "endostereo-calibration-report"
#: Resolution (px per mask cell) of the coverage mask.
COVERAGE_STEP_PX = 4

# Warning thresholds (documented in docs/calibration.md).
FEW_VIEWS = 10
POOR_COVERAGE = 0.5
HIGH_RMS_PX = 1.0
HIGH_VERTICAL_PX = 0.5
UNCERTAIN_FOCAL = 0.01  # std / f


def rectified_points(calib: StereoCalibration, points: np.ndarray, camera: int,
                     R_rect: np.ndarray, P_rect: np.ndarray) -> np.ndarray:
    """(N, 2) raw image points of camera 1 or 2 -> rectified image points, px."""
    K, D = (calib.K1, calib.D1) if camera == 1 else (calib.K2, calib.D2)
    pts = np.asarray(points, np.float64).reshape(-1, 1, 2)
    if calib.distortion_model == "fisheye":
        out = cv2.fisheye.undistortPoints(pts, K, D.reshape(4, 1), R=R_rect, P=P_rect)
    else:
        out = cv2.undistortPoints(pts, K, D, R=R_rect, P=P_rect)
    return out.reshape(-1, 2)


def vertical_errors(calib: StereoCalibration, pairs: list[tuple[np.ndarray, np.ndarray]],
                    alpha: float | None = None) -> np.ndarray:
    """|y_left - y_right| px of matching corners after rectification, all pairs concatenated.

    Rectification as ``endostereo rectify`` builds it (``Rectification.from_calibration``, default alpha).
    """
    rect = Rectification.from_calibration(calib, DEFAULT_ALPHA if alpha is None else alpha)
    dy = [np.abs(rectified_points(calib, l, 1, rect.R1, rect.P1)[:, 1] - rectified_points(calib, r, 2, rect.R2, rect.P2)[:, 1])
          for l, r in pairs]
    return np.concatenate(dy) if dy else np.zeros(0)


def coverage_mask(points: list[np.ndarray], image_size: tuple[int, int], step_px: int = COVERAGE_STEP_PX) -> np.ndarray:
    """Bool mask (H/step x W/step) of where a board was seen: union of each view's corner hull."""
    w, h = image_size
    mask = np.zeros(((h + step_px - 1) // step_px, (w + step_px - 1) // step_px), np.uint8)
    for pts in points:
        if len(pts) >= 3:
            hull = cv2.convexHull(np.round(np.asarray(pts) / step_px).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool)


def coverage(points: list[np.ndarray], image_size: tuple[int, int]) -> float:
    """Fraction of the image area inside at least one view's board (corner hull)."""
    return float(coverage_mask(points, image_size).mean())


def _intrinsics(K: np.ndarray, D: np.ndarray, std: dict | None) -> dict:
    return {
        "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
        "distortion": [float(v) for v in D],
        "std": std,
    }


def _stats(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"mean": None, "median": None, "p95": None, "max": None, "count": 0}
    return {"mean": float(values.mean()), "median": float(np.median(values)),
            "p95": float(np.percentile(values, 95)), "max": float(values.max()), "count": int(values.size)}


def build_report(solution: Solution, board: BoardSpec, source: str = "") -> dict:
    """The report as a JSON-ready dict."""
    calib = solution.calibration
    dy = vertical_errors(calib, solution.used_pairs)
    used = [v for v in solution.views if v.used]
    cov = {"left": coverage([p[0] for p in solution.used_pairs], calib.image_size),
           "right": coverage([p[1] for p in solution.used_pairs], calib.image_size)}
    angle_deg = float(np.degrees(np.linalg.norm(cv2.Rodrigues(calib.R)[0])))
    report = {
        "format": REPORT_FORMAT,
        "version": 1,
        "source": source,
        "board": board.to_dict(),
        "image_size": {"width": calib.width, "height": calib.height},
        "distortion_model": calib.distortion_model,
        "rms_px": solution.rms_px,
        "mono_rms_px": {"left": solution.mono_rms_px[0], "right": solution.mono_rms_px[1]},
        "views_used": len(used),
        "views_total": len(solution.views),
        "views": [{"name": v.name, "rms_px": v.rms_px, "rms_left_px": v.rms_left_px,
                   "rms_right_px": v.rms_right_px, "corners": v.corners, "used": v.used, "reason": v.reason}
                  for v in solution.views],
        "intrinsics": {"left": _intrinsics(calib.K1, calib.D1, solution.std[0]),
                       "right": _intrinsics(calib.K2, calib.D2, solution.std[1])},
        "baseline": calib.baseline,
        "baseline_squares": calib.baseline / board.square_size,
        "units": calib.units,
        "extrinsics": {"T": [float(v) for v in calib.T], "rotation_deg": angle_deg},
        "rectification": {"alpha": DEFAULT_ALPHA, "vertical_error_px": _stats(dy)},
        "coverage": cov,
        "solve_rounds": solution.rounds,
    }
    report["warnings"] = _warnings(report)
    return report


def _warnings(r: dict) -> list[str]:
    out = []
    if r["views_used"] < FEW_VIEWS:
        out.append(f"few views: {r['views_used']} used; 15-30 views with the board at many angles and "
                   "positions give a reliable calibration")
    for side, frac in r["coverage"].items():
        if frac < POOR_COVERAGE:
            out.append(f"poor coverage: the board covered only {frac:.0%} of the {side} image; move the board "
                       "into the corners and edges, where distortion is strongest")
    if r["rms_px"] > HIGH_RMS_PX:
        out.append(f"high error: stereo RMS {r['rms_px']:.2f} px (> {HIGH_RMS_PX} px); check the board "
                   "spec, blur and that the board is flat")
    mean_dy = r["rectification"]["vertical_error_px"]["mean"]
    if mean_dy is not None and mean_dy > HIGH_VERTICAL_PX:
        out.append(f"high error: rectified corners are {mean_dy:.2f} px apart vertically on average "
                   f"(> {HIGH_VERTICAL_PX} px); stereo matching will suffer")
    for side, intr in r["intrinsics"].items():
        std = intr["std"]
        if std and std["fx"] > UNCERTAIN_FOCAL * intr["fx"]:
            out.append(f"uncertain focal length of the {side} camera: std {std['fx']:.1f} px "
                       f"({std['fx'] / intr['fx']:.1%}); add views with the board tilted")
    rejected = [v["name"] for v in r["views"] if not v["used"] and v["rms_px"] is not None]
    if rejected:
        out.append(f"rejected {len(rejected)} outlier view(s): {', '.join(rejected)}")
    return out


def summary(r: dict) -> str:
    """Multi-line terminal summary of a report."""
    dy = r["rectification"]["vertical_error_px"]
    u = r["units"]
    squares = "" if r["board"]["square_size"] == 1 else f" ({r['baseline_squares']:.4g} squares)"
    lines = [
        f"views: {r['views_used']} used of {r['views_total']}",
        f"stereo RMS reprojection error: {r['rms_px']:.3f} px "
        f"(left alone {r['mono_rms_px']['left']:.3f}, right alone {r['mono_rms_px']['right']:.3f})",
        f"baseline: {r['baseline']:.4g} {u}{squares}, rotation {r['extrinsics']['rotation_deg']:.3f} deg",
        f"rectified vertical error: mean {dy['mean']:.3f} px, max {dy['max']:.3f} px",
    ]
    for side in ("left", "right"):
        i = r["intrinsics"][side]
        s = i["std"]
        pm = (lambda k: f" +- {s[k]:.2f}") if s else (lambda k: "")
        lines.append(f"{side}: fx {i['fx']:.2f}{pm('fx')}  fy {i['fy']:.2f}{pm('fy')}  "
                     f"cx {i['cx']:.2f}{pm('cx')}  cy {i['cy']:.2f}{pm('cy')} px")
    lines.append(f"coverage: left {r['coverage']['left']:.0%}, right {r['coverage']['right']:.0%}")
    lines += [f"warning: {w}" for w in r["warnings"]]
    return "\n".join(lines)


def write_json(report: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
    return path


def write_picture(report: dict, solution: Solution, path: str | Path) -> Path:
    """PNG: per-view error bars (left/right, unused views grey) and each image's corner coverage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    views = report["views"]
    w, h = report["image_size"]["width"], report["image_size"]["height"]
    fig = plt.figure(figsize=(11, 7.5), layout="constrained")
    grid = fig.add_gridspec(2, 2, height_ratios=(1, 1.1))
    ax = fig.add_subplot(grid[0, :])
    x = np.arange(len(views))
    for offset, key, colour, label in ((-0.2, "rms_left_px", "tab:blue", "left"), (0.2, "rms_right_px", "tab:orange", "right")):
        vals = np.array([v[key] if v[key] is not None else 0.0 for v in views])
        colours = [colour if v["used"] else "lightgrey" for v in views]
        ax.bar(x + offset, vals, width=0.4, color=colours, label=label)
    ax.axhline(report["rms_px"], color="k", lw=1, ls="--", label=f"stereo RMS {report['rms_px']:.3f} px")
    for i, v in enumerate(views):
        if v["rms_px"] is None:
            ax.text(i, 0, "x", ha="center", va="bottom", color="red")
    ax.set_xticks(x, [v["name"] for v in views], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("reprojection RMS (px)")
    ax.set_title("per-view error (grey: not used; red x: board not found in both images)")
    ax.legend(fontsize=8)
    for col, (side, index) in enumerate((("left", 0), ("right", 1))):
        ax = fig.add_subplot(grid[1, col])
        for name, view in solution.detections.items():
            det = view.left if index == 0 else view.right
            if det is None:
                continue
            used = any(v["name"] == name and v["used"] for v in views)
            ax.scatter(det.image_points[:, 0], det.image_points[:, 1], s=3 if used else 12,
                       c=None if used else "red", marker="." if used else "x")
        mask = coverage_mask([pair[index] for pair in solution.used_pairs], (w, h))
        ax.imshow(mask, cmap="Greens", vmin=0, vmax=3, extent=(0, w, h, 0), interpolation="nearest")
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.set_title(f"{side} image: corners (coverage {report['coverage'][side]:.0%}; red: unused)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
