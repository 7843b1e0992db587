"""The matchers (STTR checked by SGBM, STTR, SGBM) through the same pipeline and fusion, on synthetic recordings with ground truth.

    python3 benchmarks/matchers.py [--cases 3] [--size 320x256] [--frames 6] [--model default|FILE]
                                   [--ideal] [--motion handheld] [--instruments 0|N|seed] [--out DIR]
                                   [--variant MATCHER[:KEY=VALUE,...] ...]

For every case (``endostereo synth``, seeds 0..N-1, by default no instruments so the true mesh is
the whole scene, with them the tissue's surface is scored; camera poses from the ground truth so
both matchers get the same fusion) and every matcher,
runs ``endostereo.pipeline.reconstruct`` and prints one table:

* acc med / acc p90: distance of the mesh's vertices to the true surface, mm (lower is better);
* compl: share of the truly visible surface within --threshold mm of the mesh (higher is better);
* occ drop / vis drop: share of truly occluded (or out-of-view) pixels dropped, and of visible
  ones dropped; tissue kept: share of the visible tissue pixels kept (instruments' pixels left
  out: the masks are meant to drop them);
* depth err: median |depth - true depth| of the kept pixels, mm;
* slow err: the median over the kept pixels of |mean of depth - true depth over the window around
  the pixel|, mm (signed errors, so noise cancels; 15 px at 640 px wide,
  ``endostereo.mesh_eval.slow_depth_error_mm``): the part that fusion does not average away. On
  the report set it is larger for the consensus without the sub-pixel correction
  (``--subpixel-rounds 0``) than for SGBM on each recording where SGBM's mesh beats that
  consensus's on some measure (docs/reconstruct.md, "Where SGBM's mesh beats the consensus
  without the sub-pixel correction");
* fps: frames per second of the whole pipeline, and of the matcher alone.

With an ``sgbm`` row, the recordings where each other row's mesh beats SGBM's on each measure,
and on all three, are counted (a last column with ``--summary``, else a second table).

``--variant`` replaces the three default rows (``sttr+sgbm``, ``sttr`` and ``sgbm``, each with
the default settings) by the variants given, e.g. ``--variant sgbm --variant sttr:speckle_size=0 --variant
sttr:min_confidence=0.2``: any ``ReconstructSettings`` field, numbers parsed as such, lists with
``;`` between their items (``sttr+sgbm:sttr_scales=1;0.5``), and ``adapt=MINUTES``: STTR adapted
to each recording first, as ``reconstruct --adapt MINUTES`` does (the weights are written once
beside the case, CASE_adapted_MINUTES.pt, and reused).

``--reuse-matches`` keeps every STTR and SGBM output in OUT/matches (keyed by the matcher, its
weights and the pair's pixels), so rows that differ only after matching (``sttr_refine``,
``agreement_px``, ``max_roughness_px``, the filters, fusion) do not run the network again; use it
with ``--out`` (the fps columns then time the saved files, not the matchers).

STTR rows need trained weights (``--model``; the shipped ``default`` once it exists); without them
the table says so and shows SGBM alone. Timings depend on what else the machine runs.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np

from endostereo.cli._args import size_wxh
from endostereo.errors import InputError
from endostereo.io.exr import read_exr
from endostereo.io.ply import read_mesh_ply
from endostereo.matching import Matcher, MatchResult
from endostereo.mesh_eval import slow_depth_error_mm, surface_metrics, synthetic_reference_points
from endostereo.pipeline import MATCHERS, ReconstructSettings, reconstruct
from endostereo.sttr.checkpoint import DEFAULT_WEIGHTS
from endostereo.synth.recording import SynthConfig, write_recording
from endostereo.synth.sensor import Effects



def pixel_scores(case: Path, out: Path, frames: list[int]) -> dict:
    """Dropped shares, depth error and slow depth error of a run against the case's ground truth."""
    occluded, visible, tissue, errors, slow = [], [], [], [], []
    for i in frames:
        depth = read_exr(out / "depth" / f"{i:06d}.exr")
        truth = read_exr(case / "ground_truth" / "depth" / f"{i:06d}.exr")
        occ = cv2.imread(str(case / "ground_truth" / "occlusion" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
        instrument = case / "ground_truth" / "instrument" / f"{i:06d}.png"
        on_tool = (cv2.imread(str(instrument), cv2.IMREAD_GRAYSCALE) != 0) if instrument.is_file() else \
            np.zeros(occ.shape, bool)
        dropped = ~np.isfinite(depth)
        occluded.append(dropped[occ != 0])
        visible.append(dropped[occ == 0])
        tissue.append(dropped[(occ == 0) & ~on_tool])
        errors.append(np.abs(depth - truth)[~dropped & np.isfinite(truth)])
        slow.append(slow_depth_error_mm(depth, truth))
    occluded, visible, tissue, errors, slow = (np.concatenate(x) for x in (occluded, visible, tissue, errors, slow))
    return {"occ_drop": float(occluded.mean()) if occluded.size else float("nan"),
            "vis_drop": float(visible.mean()), "tissue_kept": 1.0 - float(tissue.mean()),
            "depth_err_mm": _median(errors), "slow_err_mm": _median(slow)}


def _instrument_count(text: str) -> int | None:
    """``--instruments``: a count, or "seed" (None: drawn from each case's seed)."""
    return None if text == "seed" else int(text)


def _median(values: np.ndarray) -> float:
    return float(np.median(values)) if values.size else float("nan")


def beats_sgbm(pairs: list[tuple[dict, dict]]) -> tuple[int, int, int, int]:
    """Of (row, SGBM's row on the same recording) pairs: how many rows have the lower median
    error, the lower p90 error, the higher completeness, and all three."""
    wins = [(r["accuracy_median_mm"] < g["accuracy_median_mm"], r["accuracy_p90_mm"] < g["accuracy_p90_mm"],
             r["completeness"] > g["completeness"]) for r, g in pairs]
    return (*(sum(w[k] for w in wins) for k in range(3)), sum(all(w) for w in wins))


def _variant(text: str) -> tuple[str, dict]:
    """``MATCHER[:KEY=VALUE,...]`` -> (label, settings overrides); a list value separates its
    items by ``;`` (``sttr+sgbm:sttr_scales=1;0.5``)."""
    matcher, _, rest = text.partition(":")
    overrides: dict = {"matcher": matcher}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        if ";" in value:
            overrides[key] = value.replace(";", ",")  # the settings read "1,0.5"
            continue
        try:
            overrides[key] = float(value) if "." in value or "e" in value.lower() else int(value)
        except ValueError:
            overrides[key] = value
    return text, overrides


class SavedMatches:
    """``inner``'s results, each computed once and kept in ``folder`` (every field, so the
    multi-scale STTR's spread and sizes reach the refinement and the consensus as computed),
    keyed by the matcher's description, the weights file the run names (path, size, modification
    time) and the pair's pixels. ``build_matcher`` wraps SGBM and the multi-scale STTR, before
    the refinement, so every refine and consensus setting shares their saved results."""

    def __init__(self, inner: Matcher, folder: Path, weights: str) -> None:
        self.inner, self.folder, self.name, self.weights = inner, folder, inner.name, weights
        path = DEFAULT_WEIGHTS if weights == "default" else Path(weights)
        key = {"matcher": inner.describe(),
               "weights": [weights, *((path.stat().st_size, path.stat().st_mtime_ns) if path.is_file() else ())]}
        self.key = json.dumps(key, sort_keys=True, default=str)

    def describe(self) -> dict:
        return self.inner.describe()

    def within(self, smallest_px: float, largest_px: float) -> "SavedMatches":
        """SGBM's narrowed window, saved under its own key."""
        narrowed = self.inner.within(smallest_px, largest_px)
        return self if narrowed is self.inner else SavedMatches(narrowed, self.folder, self.weights)

    def _path(self, left_rect: np.ndarray, right_rect: np.ndarray) -> Path:
        digest = hashlib.sha1(self.key.encode() + left_rect.tobytes() + right_rect.tobytes()).hexdigest()
        return self.folder / f"{self.name}-{digest[:20]}.npz"

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        path = self._path(left_rect, right_rect)
        if path.is_file():
            return MatchResult.load(path)
        result = self.inner.match(left_rect, right_rect)
        result.save(path)
        return result


def adapted_weights(case: Path, minutes: float, model: str) -> Path:
    """STTR adapted to ``case`` for ``minutes`` from ``model`` (as ``reconstruct --adapt`` does,
    with the adaptation's defaults), written once to CASE_adapted_MINUTES.pt beside the case and
    reused by later rows and runs that start from the same ``model`` (its .json says which)."""
    from endostereo.train.adapt import AdaptConfig, adapt_recording

    weights = case.with_name(f"{case.name}_adapted_{minutes:g}.pt")
    meta = weights.with_suffix(".json")
    if not (weights.is_file() and meta.is_file() and json.loads(meta.read_text())["adapted_from"] == model):
        result = adapt_recording(case, weights, model=model, cfg=AdaptConfig(minutes=minutes), progress=False)
        print(f"{case.name}: adapted in {result.steps} steps, held-out score {result.score_before:.2f} -> "
              f"{result.score_after:.2f} %", flush=True)
    return weights


def run_case(case: Path, out: Path, overrides: dict, model: str, threshold_mm: float,
             matches: Path | None = None) -> dict:
    overrides = dict(overrides)
    minutes = overrides.pop("adapt", None)
    if minutes is not None:
        model = str(adapted_weights(case, float(minutes), model))
    settings = ReconstructSettings.load(case, **{"model": model, **overrides}, poses=str(case / "ground_truth" / "poses.txt"),
                                        rerun="off", progress=False, overwrite=True)
    wrap = None if matches is None else (lambda inner: SavedMatches(inner, matches, settings.matching.model))
    summary = reconstruct(case, out, settings, wrap_matcher=wrap)
    frames = summary.frames_done
    metrics = surface_metrics(read_mesh_ply(out / "mesh.ply"), read_mesh_ply(case / "ground_truth" / "mesh.ply"),
                              synthetic_reference_points(case, frames, tissue_only=True), threshold_mm)
    timing = summary.report["timing"]
    return {**metrics.to_dict(), **pixel_scores(case, out, frames), "fps": timing["frames_per_s"],
            "matcher_fps": timing["matcher_frames_per_s"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", type=int, default=3, help="synthetic cases (seeds 0..N-1)")
    parser.add_argument("--size", type=size_wxh, default=(320, 256), help="WxH of each view")
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--seeds", default=None, metavar="S,S,...",
                        help="the cases' seeds (default 0 .. --cases - 1)")
    parser.add_argument("--family", default="default", choices=("default", "heldout"),
                        help="the synthetic scene family (heldout: rendered unlike the training data, for reporting)")
    parser.add_argument("--motion", default="handheld", help="camera motion of the cases (poses come from ground truth)")
    parser.add_argument("--ideal", action="store_true", help="no photometric differences between the views")
    parser.add_argument("--model", default="default", help="STTR weights: default or a checkpoint file")
    parser.add_argument("--threshold", type=float, default=2.0, help="completeness distance, mm")
    parser.add_argument("--instruments", type=_instrument_count, default=0,
                        help="instruments in each case (their pixels are no tissue); seed: as endostereo synth "
                             "draws them from each case's seed (1 - 2, none for one seed in ten)")
    parser.add_argument("--variant", action="append", type=_variant, default=None,
                        help="MATCHER[:KEY=VALUE,...]: a row of its own (repeatable; default: every matcher)")
    parser.add_argument("--out", default=None, help="keep the cases and runs here (default: a temporary folder)")
    parser.add_argument("--summary", action="store_true",
                        help="print one row per variant, its mean over the cases (default: every case, then the means)")
    parser.add_argument("--reuse-matches", action="store_true",
                        help="keep STTR's and SGBM's outputs in OUT/matches and reuse them across rows and runs")
    args = parser.parse_args()
    variants = args.variant or [_variant(m) for m in MATCHERS]

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out or tmp)
        rows, notes = [], []
        seeds = [int(v) for v in args.seeds.split(",")] if args.seeds else list(range(args.cases))
        for seed in seeds:
            case = root / f"case{seed}"
            if not (case / "ground_truth").is_dir():
                effects = Effects.ideal() if args.ideal else Effects()
                write_recording(case, SynthConfig(size=args.size, frames=args.frames, seed=seed, motion=args.motion,
                                                  instruments=args.instruments, effects=effects, family=args.family),
                                progress=False)
            for k, (label, overrides) in enumerate(variants):
                try:
                    rows.append((f"case{seed}", label, run_case(case, root / f"case{seed}_run{k}", overrides,
                                                                args.model, args.threshold,
                                                                root / "matches" if args.reuse_matches else None)))
                except InputError as exc:
                    notes.append(f"{label} on case{seed}: {exc}")

        w, h = args.size
        print(f"\nMatchers through the same fusion; synthetic cases of the {args.family} family, {w}x{h} (seeds {', '.join(map(str, seeds))}), {args.frames} frames, "
              f"motion {args.motion}, {'seed-drawn' if args.instruments is None else args.instruments} instruments{', ideal' if args.ideal else ''}; completeness within {args.threshold:g} mm")
        sgbm = {case: r for case, m, r in rows if m == "sgbm"}
        wins = {label: beats_sgbm([(r, sgbm[case]) for case, m, r in rows if m == label and case in sgbm])
                for label, _ in variants if sgbm and label != "sgbm"}
        scored = ("accuracy_median_mm", "accuracy_p90_mm", "completeness", "occ_drop", "vis_drop", "tissue_kept",
                  "depth_err_mm", "slow_err_mm")
        header = ("case", "matcher", "acc med mm", "acc p90 mm", "compl", "occ drop", "vis drop", "tissue kept",
                  "depth err mm", "slow err mm")
        if args.summary:
            header += ((f"beats sgbm of {len(sgbm)}: med / p90 / compl / all",) if wins else ())
        else:
            header += ("fps", "matcher fps")
        print(" | ".join(f"{c:>12}" for c in header))
        for case, matcher, r in ([] if args.summary else rows):
            values = (case, matcher, f"{r['accuracy_median_mm']:.2f}", f"{r['accuracy_p90_mm']:.2f}", f"{r['completeness']:.3f}",
                      f"{r['occ_drop']:.3f}", f"{r['vis_drop']:.3f}", f"{r['tissue_kept']:.3f}",
                      f"{r['depth_err_mm']:.2f}", f"{r['slow_err_mm']:.3f}",
                      f"{r['fps']:.2f}", f"{r['matcher_fps']:.2f}")
            print(" | ".join(f"{v:>12}" for v in values))
        for label, _ in variants:
            mine = [r for _, m, r in rows if m == label]
            if mine:
                cells = [f"{np.mean([r[k] for r in mine]):>12.3f}" for k in scored]
                if args.summary and wins:
                    cells.append(" / ".join(map(str, wins[label])) if label in wins else "-")
                print(f"{'mean':>12} | {label:>12} | " + " | ".join(cells))
        if wins and not args.summary:
            print(f"\nRecordings (of {len(sgbm)}) where each matcher's mesh beats sgbm's: lower median and p90 "
                  "error, higher completeness, all three")
            print(" | ".join(f"{c:>12}" for c in ("matcher", "acc med", "acc p90", "compl", "all three")))
            for label, counts in wins.items():
                print(" | ".join(f"{v:>12}" for v in (label, *counts)))
        for note in dict.fromkeys(notes):
            print("note:", note)


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "matchers")
