"""What each rule of the default consensus decides, and how far off STTR and SGBM are there, on tuning and report recordings side by side.

    python3 benchmarks/consensus_rules.py [--group 640x512|near_1280x1024 ...] [--out DIR]
        [--reuse-matches] [--results-name consensus_rules]

Every frame of each synthetic recording of each group (:data:`GROUPS`: 640 x 512, and near tissue
at 1280 x 1024; ``endostereo synth``: the tuning set from the default family, the report set from
``--family heldout``) is rectified and matched by the default
``sttr+sgbm`` as ``reconstruct`` does (:func:`endostereo.pipeline.runner.build_matcher`); each of
its pixels that the ground truth marks visible (instruments left out) falls under one of the
consensus's rules (:data:`endostereo.matching.consensus.RULES`, :attr:`MatchResult.rule`). Per set
and rule: the share of those pixels, whether the rule trusts them, the depth error (median / p90,
mm) of STTR's disparity there (shifted onto SGBM, as the rules see it), of SGBM's where SGBM answers,
and of the value the default keeps (the consensus's, after the sub-pixel correction,
:mod:`endostereo.matching.subpixel`), and the share of the pixels where STTR is the closer of the
two; the two sets side by side. Depth error: ``|Z_true * d_true / d - Z_true|``, the depth a disparity d gives on the same rig.

This is the evidence a rule rests on (docs/reconstruct.md, "Decisions"): a rule that keeps the
closer answer on the tuning set and not on the report set holds only where it was tuned.
``--reuse-matches`` shares ``benchmarks/matchers.py``'s saved STTR and SGBM outputs (each set's
folder's ``matches/``).
"""
from __future__ import annotations

import argparse
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endostereo.io.exr import read_exr
from endostereo.matching.consensus import RULES, TRUSTED_RULES
from endostereo.pipeline import ReconstructSettings
from endostereo.pipeline.recording import open_recording
from endostereo.pipeline.runner import build_matcher
from endostereo.synth.recording import SynthConfig, write_recording
from endostereo.synth.sensor import Effects

from matchers import SavedMatches  # noqa: E402 (benchmarks/ is the script's folder)


def depth_error_mm(disparity_px: np.ndarray, true_disparity_px: np.ndarray, true_depth_mm: np.ndarray) -> np.ndarray:
    """|depth a disparity gives - true depth|, mm, on the rig whose true disparity and depth are
    given (Z = f B / d, so Z(d) = Z_true d_true / d); infinite where a disparity is given but not
    positive (no depth in front of the camera), NaN where none is given."""
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.where(disparity_px > 0, true_depth_mm * true_disparity_px / disparity_px, np.inf)
        return np.where(np.isnan(disparity_px), np.nan, np.abs(depth - true_depth_mm))


def recording_errors(case: Path, matches: Path | None) -> dict[str, list[np.ndarray]]:
    """Per rule, arrays (one per frame) of [STTR's, SGBM's, the kept value's] depth error, mm, at
    the visible pixels of ``case``'s frames (3 x N each)."""
    settings = ReconstructSettings.load(case, rerun="off", progress=False)
    recording = open_recording(case)
    wrap = None if matches is None else (lambda inner: SavedMatches(inner, matches, settings.matching.model))
    matcher = build_matcher(settings, recording.rectification, wrap=wrap)
    errors: dict[str, list[np.ndarray]] = {name: [] for name in RULES}
    for item in recording.source.frames():
        left, right = recording.rectification.rectify(item.left, item.right)
        result = matcher.match(left, right)
        sttr, sgbm = getattr(matcher, "inner", matcher).last_parts  # the consensus inside the sub-pixel step
        truth = case / "ground_truth"
        d_true = read_exr(truth / "disparity" / f"{item.index:06d}.exr")
        z_true = read_exr(truth / "depth" / f"{item.index:06d}.exr")
        visible = cv2.imread(str(truth / "occlusion" / f"{item.index:06d}.png"), cv2.IMREAD_GRAYSCALE) == 0
        instrument = truth / "instrument" / f"{item.index:06d}.png"
        if instrument.is_file():
            visible &= cv2.imread(str(instrument), cv2.IMREAD_GRAYSCALE) == 0
        visible &= np.isfinite(d_true) & np.isfinite(z_true)
        sgbm_d = np.where(sgbm.occlusion_prob > 0.5, np.nan, sgbm.disparity_px)
        per_pixel = np.stack([depth_error_mm(d, d_true, z_true)
                              for d in (sttr.disparity_px + np.float32(result.sttr_offset_px or 0.0), sgbm_d,
                                        result.disparity_px)])
        for k, name in enumerate(RULES):
            errors[name].append(per_pixel[:, visible & (result.rule == k)])
    return errors


def _median_p90(values: np.ndarray) -> str:
    """Median / p90 of the given errors (NaN: no answer, left out; an infinite one counts as the
    largest), each the nearest order statistic, so an infinite error is never interpolated."""
    values = values[~np.isnan(values)]
    if values.size == 0:
        return "-"
    return " / ".join(f"{np.percentile(values, q, method='nearest'):.2f}" for q in (50, 90))


def rule_figures(errors: dict[str, list[np.ndarray]]) -> dict[str, dict]:
    """Per rule with pixels: its share of the visible pixels (%), STTR's, SGBM's and the kept
    value's depth error (median / p90 mm) and the share where STTR is the closer of the two (%)."""
    joined = {name: np.concatenate(parts, axis=1) for name, parts in errors.items() if parts}
    total = sum(e.shape[1] for e in joined.values())
    figures = {}
    for name, e in joined.items():
        if e.shape[1] == 0:
            continue
        both = ~np.isnan(e[0]) & ~np.isnan(e[1])
        figures[name] = {"share": f"{100 * e.shape[1] / total:.1f}", "sttr": _median_p90(e[0]),
                         "sgbm": _median_p90(e[1]), "kept": _median_p90(e[2]),
                         "closer": f"{100 * np.mean(e[0][both] < e[1][both]):.0f}" if both.any() else "-"}
    return figures


@dataclass(frozen=True)
class Group:
    """Recordings of one size scored together: the tuning seeds (default family) beside the
    report seeds (held-out family)."""

    name: str
    size: tuple[int, int]
    frames: int
    instruments: int
    tuning_seeds: tuple[int, ...]
    report_seeds: tuple[int, ...]


#: The default groups: the matchers' tuning and report sets at 640 x 512 (``matchers_offset_tuning``,
#: ``report_heldout``) and near tissue at 1280 x 1024 (``matchers_offset_near``, ``report_near_1280``).
GROUPS = (Group("640x512", (640, 512), 5, 1, (0, 1, 2, 3), tuple(range(8))),
          Group("near_1280x1024", (1280, 1024), 4, 0, (11, 5, 7), (12, 37, 10, 17)))


def group_figures(group: Group, root: Path, reuse_matches: bool) -> dict[str, dict[str, dict]]:
    """{"tuning" | "report": :func:`rule_figures`} of ``group``, its recordings in
    ROOT/NAME/tuning and ROOT/NAME/report (written where missing)."""
    sets = {}
    for label, family, seeds in (("tuning", "default", group.tuning_seeds), ("report", "heldout", group.report_seeds)):
        folder = root / group.name / label
        errors: dict[str, list[np.ndarray]] = {name: [] for name in RULES}
        for seed in seeds:
            case = folder / f"case{seed}"
            if not (case / "ground_truth").is_dir():
                write_recording(case, SynthConfig(size=group.size, frames=group.frames, seed=seed, motion="handheld",
                                                  instruments=group.instruments, effects=Effects(), family=family),
                                progress=False)
            for name, parts in recording_errors(case, folder / "matches" if reuse_matches else None).items():
                errors[name] += parts
        sets[label] = rule_figures(errors)
    return sets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--group", action="append", choices=[g.name for g in GROUPS], default=None,
                        help="score only this group (repeatable; default: all of them)")
    parser.add_argument("--out", default=None, help="keep the recordings in OUT/GROUP/tuning and OUT/GROUP/report "
                        "(each benchmarks/matchers.py's --out for that set, to share its recordings and matches)")
    parser.add_argument("--reuse-matches", action="store_true", help="keep and reuse STTR's and SGBM's outputs in "
                        "each folder's matches/")
    args = parser.parse_args()
    groups = [g for g in GROUPS if args.group is None or g.name in args.group]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out or tmp)
        figures = {g.name: group_figures(g, root, args.reuse_matches) for g in groups}
    print("\nThe consensus's rules on synthetic recordings; " + "; ".join(
        f"{g.name}: {g.frames} frames, {g.instruments} instruments, tuning seeds (default family) "
        f"{', '.join(map(str, g.tuning_seeds))}, report seeds (held-out family) {', '.join(map(str, g.report_seeds))}"
        for g in groups) + "; visible tissue pixels; depth error median / p90 mm")
    print("recordings | rule | trusted | share %, tuning / report | STTR err mm, tuning | STTR err mm, report | "
          "SGBM err mm, tuning | SGBM err mm, report | kept err mm, tuning | kept err mm, report | "
          "STTR closer %, tuning / report")
    dash = {"share": "-", "sttr": "-", "sgbm": "-", "kept": "-", "closer": "-"}
    for g in groups:
        sets = figures[g.name]
        for name in RULES:
            if not any(name in f for f in sets.values()):
                continue
            t, r = sets["tuning"].get(name, dash), sets["report"].get(name, dash)
            print(" | ".join((g.name, name, "yes" if name in TRUSTED_RULES else "no", f"{t['share']} / {r['share']}",
                              t["sttr"], r["sttr"], t["sgbm"], r["sgbm"], t["kept"], r["kept"],
                              f"{t['closer']} / {r['closer']}")))


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "consensus_rules")
