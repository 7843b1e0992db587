#!/usr/bin/env python3
"""Two (or more) runs of the same video side by side in one Rerun viewer, on one timeline.

Each run's recording is copied under its own label (``/LABEL/world/...``); the layout puts a
column per run (3-D scene, left image with drops, depth, disparity, confidence) and time series
that overlay the runs (share of pixels kept, seconds per stage). Scrubbing moves all runs.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from endostereo.errors import EndostereoError, InputError
from endostereo.review import find_recording
from endostereo.sinks.rerun import RecordingWriter, compare_blueprint, review_hints

EPILOG = """\
examples:
  python apps/compare_runs.py case/sttr case/sgbm --out compare.rrd
  python apps/compare_runs.py case/sttr case/sgbm --labels STTR SGBM --out compare.rrd
  endostereo review compare.rrd --web
"""


def default_label(target: Path) -> str:
    """A run's folder name, or its parent's when the run went to the default ``endostereo/``."""
    target = target.resolve()
    folder = target.parent if target.suffix == ".rrd" else target
    return folder.parent.name if folder.name == "endostereo" else folder.name


def entity_label(label: str) -> str:
    """A label usable as one entity path part."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", label).strip("_") or "run"


def unique_labels(labels: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for label in labels:
        seen[label] = seen.get(label, 0) + 1
        out.append(label if seen[label] == 1 else f"{label}_{seen[label]}")
    return out


def compare(targets: list[Path], out: Path, labels: list[str] | None = None) -> list[str]:
    """Write ``out`` with the runs side by side; returns the labels used."""
    if len(targets) < 2:
        raise InputError("compare needs at least two runs")
    recordings = [find_recording(t) for t in targets]
    if labels is not None and len(labels) != len(targets):
        raise InputError(f"{len(labels)} labels for {len(targets)} runs")
    names = unique_labels([entity_label(l) for l in (labels or [default_label(t) for t in targets])])
    with RecordingWriter(out, name="compare " + " vs ".join(names)) as writer:
        for name, rrd in zip(names, recordings):
            writer.copy_run(rrd, prefix=name)
        writer.send_layout(compare_blueprint(names, names, [review_hints(rrd) for rrd in recordings]))
    return names


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="compare_runs.py",
        description="Put runs of the same video side by side in one Rerun recording, on one timeline.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="run folders or .rrd files (two or more)")
    parser.add_argument("--labels", nargs="+", help="one label per run (default: the run folders' names)")
    parser.add_argument("--out", type=Path, default=Path("compare.rrd"), help="recording to write (default compare.rrd)")
    args = parser.parse_args(argv)
    try:
        names = compare(args.runs, args.out, args.labels)
    except EndostereoError as exc:
        print(f"compare_runs: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({', '.join(names)}); view it with: endostereo review {args.out} [--web]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
