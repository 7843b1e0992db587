"""What each rule of the default consensus decides, and how far off STTR and SGBM are there, on tuning and report recordings side by side.

    python3 benchmarks/consensus_rules.py [--size 640x512] [--frames 5] [--instruments 1]
        [--tuning-seeds 0,1,2,3] [--report-seeds 0,1,2,3,4,5,6,7] [--out DIR]
        [--tuning-out DIR] [--report-out DIR] [--reuse-matches] [--results-name consensus_rules]

Every frame of each synthetic recording (``endostereo synth``: the tuning set from the default
family, the report set from ``--family heldout``) is rectified and matched by the default
``sttr+sgbm`` as ``reconstruct`` does (:func:`endostereo.pipeline.runner.build_matcher`); each of
its pixels that the ground truth marks visible (instruments left out) falls under one of the
consensus's rules (:data:`endostereo.matching.consensus.RULES`, :attr:`MatchResult.rule`). Per set
and rule: the share of those pixels, whether the rule trusts them, the depth error (median / p90,
mm) of STTR's disparity there (shifted onto SGBM, as the rules see it), of SGBM's where SGBM answers,
and of the value the consensus keeps, and the share of the pixels where STTR is the closer of the
two; the two sets side by side. Depth error: ``|Z_true * d_true / d - Z_true|``, the depth a disparity d gives on the same rig.

This is the evidence a rule rests on (docs/reconstruct.md, "Decisions"): a rule that keeps the
closer answer on the tuning set and not on the report set holds only where it was tuned.
``--reuse-matches`` shares ``benchmarks/matchers.py``'s saved STTR and SGBM outputs (OUT/matches).
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from endostereo.cli._args import size_wxh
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
        sttr, sgbm = matcher.last_parts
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=size_wxh, default=(640, 512), help="WxH of each view")
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--instruments", type=int, default=1, help="instruments in each recording")
    parser.add_argument("--tuning-seeds", default="0,1,2,3", help="default-family seeds (the tuning set)")
    parser.add_argument("--report-seeds", default="0,1,2,3,4,5,6,7", help="held-out family seeds (the report set)")
    parser.add_argument("--out", default=None, help="keep the recordings here: DIR/tuning/caseN, DIR/report/caseN "
                        "(benchmarks/matchers.py's --out for each family, to share its recordings and matches)")
    parser.add_argument("--tuning-out", default=None, help="the tuning recordings' folder (default OUT/tuning)")
    parser.add_argument("--report-out", default=None, help="the report recordings' folder (default OUT/report)")
    parser.add_argument("--reuse-matches", action="store_true", help="keep and reuse STTR's and SGBM's outputs in "
                        "each folder's matches/")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out or tmp)
        folders = {"tuning": Path(args.tuning_out or root / "tuning"), "report": Path(args.report_out or root / "report")}
        sets = {}
        for label, family, seeds in (("tuning", "default", args.tuning_seeds), ("report", "heldout", args.report_seeds)):
            errors: dict[str, list[np.ndarray]] = {name: [] for name in RULES}
            for seed in (int(s) for s in seeds.split(",")):
                case = folders[label] / f"case{seed}"
                if not (case / "ground_truth").is_dir():
                    write_recording(case, SynthConfig(size=args.size, frames=args.frames, seed=seed, motion="handheld",
                                                      instruments=args.instruments, effects=Effects(), family=family),
                                    progress=False)
                matches = folders[label] / "matches" if args.reuse_matches else None
                for name, parts in recording_errors(case, matches).items():
                    errors[name] += parts
            sets[label] = rule_figures(errors)
        w, h = args.size
        print(f"\nThe consensus's rules on synthetic recordings, {w}x{h}, {args.frames} frames, {args.instruments} "
              f"instruments (tuning: default family, seeds {args.tuning_seeds}; report: held-out family, seeds "
              f"{args.report_seeds}); visible tissue pixels; depth error median / p90 mm")
        print("rule | trusted | share %, tuning / report | STTR err mm, tuning | STTR err mm, report | SGBM err mm, "
              "tuning | SGBM err mm, report | kept err mm, tuning | kept err mm, report | STTR closer %, tuning / report")
        dash = {"share": "-", "sttr": "-", "sgbm": "-", "kept": "-", "closer": "-"}
        for name in RULES:
            if not any(name in figures for figures in sets.values()):
                continue
            t, r = sets["tuning"].get(name, dash), sets["report"].get(name, dash)
            print(" | ".join((name, "yes" if name in TRUSTED_RULES else "no", f"{t['share']} / {r['share']}",
                              t["sttr"], r["sttr"], t["sgbm"], r["sgbm"], t["kept"], r["kept"],
                              f"{t['closer']} / {r['closer']}")))


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "consensus_rules")
