"""Where the default pipeline's time goes, per stage, at 1280 x 1024 and 640 x 512.

    python3 benchmarks/profile_pipeline.py [--sizes 1280x1024,640x512] [--frames 8] [--seed 11]
                                           [--matcher sttr+sgbm] [--out DIR]

For each size, ``endostereo synth --family heldout`` writes a recording (held out: no default was
chosen on it; a handheld camera) and ``reconstruct`` runs it with the defaults (instrument masks
on, Rerun off) and the recording's true camera poses (so the meshes compare the matchers, not
pose estimates), with SGBM and the multi-scale STTR timed where ``build_matcher`` wraps them. Then ``--matcher
sgbm`` runs the same recording. One row per size: seconds per frame of each stage and its
share of all stage time (the stages run on four threads, so the shares are of work, not of the
wall):

* STTR, its sizes: the network at every size and their median;
* refinement + consensus: the rest of ``match`` (edge refinement, SGBM's window, the combination);
* SGBM: the consensus's SGBM;
* instruments, decode + rectify, filter, fuse, write: the pipeline's other stages.

Then the wall time per frame of the default and of ``--matcher sgbm`` (each run ``--repeats``
times, alternated, the fastest kept), their ratio, and the
default pipeline's rate as a share of its matcher's alone (what the other stages, overlapped on
the same two cores, cost it), and each mesh's accuracy (distance of its vertices to the true
surface, median and p90, mm) and completeness (share of the visible tissue within 2 mm).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from endostereo.benchmarking import write_result
from endostereo.cli._args import size_wxh
from endostereo.io.ply import read_mesh_ply
from endostereo.mesh_eval import surface_metrics, synthetic_reference_points
from endostereo.pipeline import ReconstructSettings, reconstruct
from endostereo.synth.recording import SynthConfig, write_recording


class Timed:
    """A matcher whose ``match`` calls add their seconds to ``seconds[label]``."""

    def __init__(self, inner, seconds: dict, label: str) -> None:
        self.inner, self.seconds, self.label, self.name = inner, seconds, label, inner.name

    def describe(self) -> dict:
        return self.inner.describe()

    def within(self, smallest_px: float, largest_px: float) -> "Timed":
        return Timed(self.inner.within(smallest_px, largest_px), self.seconds, self.label)

    def match(self, left_rect, right_rect):
        start = time.perf_counter()
        result = self.inner.match(left_rect, right_rect)
        self.seconds[self.label] += time.perf_counter() - start
        return result



def mesh_scores(case: Path, out: Path, frames: list[int]) -> dict:
    """Accuracy (median, p90, mm) and completeness (within 2 mm) of a run's mesh."""
    metrics = surface_metrics(read_mesh_ply(out / "mesh.ply"), read_mesh_ply(case / "ground_truth" / "mesh.ply"),
                              synthetic_reference_points(case, frames, tissue_only=True), 2.0)
    return {"acc med mm": metrics.accuracy_median_mm, "acc p90 mm": metrics.accuracy_p90_mm,
            "compl": metrics.completeness}


def profile(case: Path, out: Path, matcher: str) -> tuple[dict, float, int, float, dict]:
    """(seconds per stage, wall seconds, frames, the pipeline's rate over the matcher's alone,
    the mesh's scores) of one run."""
    parts: dict[str, float] = defaultdict(float)

    def wrap(inner):
        return Timed(inner, parts, "SGBM" if inner.name == "sgbm" else "STTR, its sizes")

    settings = ReconstructSettings.load(case, matcher=matcher, poses=str(case / "ground_truth" / "poses.txt"),
                                        rerun="off", progress=False, overwrite=True)
    summary = reconstruct(case, out, settings, wrap_matcher=wrap)
    timing = summary.report["timing"]
    stages = {name: s["total_s"] for name, s in timing["stages"].items()}
    seconds = dict(parts)
    if matcher != "sgbm":
        seconds["refinement + consensus"] = stages.pop("match") - sum(parts.values())
    else:
        seconds["SGBM"] = stages.pop("match")
    seconds["decode + rectify"] = stages.pop("decode", 0.0) + stages.pop("rectify", 0.0)
    seconds.update(stages)
    return (seconds, timing["wall_s"], timing["frames_processed"], timing["frames_per_s"] / timing["matcher_frames_per_s"],
            mesh_scores(case, out, summary.frames_done))


def _scores(scores: dict) -> str:
    return f"{scores['acc med mm']:.3f} / {scores['acc p90 mm']:.3f}, {scores['compl']:.3f}"


def per_size(stages: list[dict], walls: list[dict]) -> list[dict]:
    """One row per size: each stage's seconds per frame (its share of all stage time), then the
    wall seconds per frame of the default and of SGBM, their ratio and the overlap."""
    rows = []
    for wall in walls:
        row = {"size": wall["size"]}
        for stage in (r for r in stages if r["size"] == wall["size"]):
            row[stage["stage"]] = f"{stage['s per frame']:.3f} ({stage['share %']:.0f} %)"
        rows.append({**row, **{k: v for k, v in wall.items() if k != "size"}})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="1280x1024,640x512", metavar="WxH,...")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2, help="runs of each matcher, alternated; the fastest counts")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--matcher", default="sttr+sgbm", help="the matcher profiled (default: the default)")
    parser.add_argument("--out", default=None, help="keep the recordings and runs here (default: a temporary folder)")
    args = parser.parse_args()

    rows, walls = [], []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out or tmp)
        for size in (size_wxh(s) for s in args.sizes.split(",")):
            label = f"{size[0]}x{size[1]}"
            case = root / f"heldout_{label}"
            if not (case / "ground_truth").is_dir():
                write_recording(case, SynthConfig(size=size, frames=args.frames, seed=args.seed, family="heldout"),
                                progress=False)
            # Default and SGBM alternate, each run --repeats times; the fastest of each counts, so a
            # drift of the shared machine's speed falls on both alike.
            runs: dict[str, list] = {}
            for _ in range(args.repeats):
                for m in (args.matcher, "sgbm"):
                    runs.setdefault(m, []).append(profile(case, root / f"run_{label}_{m.replace('+', '_')}", m))
            seconds, wall_s, frames, overlap, scores = min(runs[args.matcher], key=lambda r: r[1])
            total = sum(seconds.values())
            for stage, s in sorted(seconds.items(), key=lambda kv: -kv[1]):
                rows.append({"size": label, "stage": stage, "s per frame": s / frames, "share %": 100 * s / total})
                print(rows[-1], flush=True)
            _, sgbm_wall_s, sgbm_frames, _, sgbm_scores = min(runs["sgbm"], key=lambda r: r[1])
            walls.append({"size": label, "default s per frame": wall_s / frames,
                          "sgbm s per frame": sgbm_wall_s / sgbm_frames,
                          "default / sgbm": (wall_s / frames) / (sgbm_wall_s / sgbm_frames),
                          "rate / matcher's alone %": 100 * overlap,
                          "default mesh: acc med / p90 mm, compl": _scores(scores),
                          "sgbm mesh": _scores(sgbm_scores)})
            print(walls[-1], flush=True)
    write_result("profile_pipeline", {"seconds per frame (share of stage time)": per_size(rows, walls)},
                 about=f"The {args.matcher} pipeline with its defaults on synth --family heldout recordings "
                       f"(seed {args.seed}, {args.frames} frames): seconds per frame of each stage and its share of "
                       "all stage time (the stages overlap on four threads); then wall seconds per frame beside "
                       "--matcher sgbm on the same recording, the pipeline's rate as a share of its matcher's alone, and both "
                       "meshes' accuracy (median / p90 mm) and completeness (within 2 mm); true camera poses.",
                 title="Where the default pipeline's time goes",
                 split="report: held-out family")


if __name__ == "__main__":
    main()
