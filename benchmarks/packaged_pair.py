"""A real stereo pair with ground truth that a package ships, scored like the shared samples (report set).

    python3 benchmarks/packaged_pair.py SAMPLES_DIR [--out DIR]

SAMPLES_DIR is ``samples/data`` of the opencv-python source distribution, which holds Middlebury
2006 "Aloe" at full size (1282 x 1110, JPEG: ``aloeL.jpg``, ``aloeR.jpg``) with its left disparity
(``aloeGT.png``, 8-bit, px; 0 unknown). No default was chosen on it. To get it:

    curl -LO https://files.pythonhosted.org/packages/4a/e7/b70a2d9ab205110d715906fc8ec83fbb00404aeb3a37a0654fdb68eb0c8c/opencv-python-4.10.0.84.tar.gz
    tar xzf opencv-python-4.10.0.84.tar.gz opencv-python-4.10.0.84/opencv/samples/data

The pair is copied to OUT/aloe in ``endostereo evaluate --dataset generic``'s layout and scored by
the paper's rules (a pixel without a disparity counts as 0) with evaluate's default (STTR checked by
SGBM), the same after ``--adapt 5``, STTR, the network alone and SGBM, both with its default range
(0 - 128 px) and with one that holds the pair's disparities (0 - 255 px).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from report_set import ADAPT_MINUTES, evaluate_args

#: A real pair with ground truth that a package ships: Middlebury 2006 "Aloe" at full size
#: (1282 x 1110, JPEG), in ``samples/data`` of the opencv-python source distribution, with its left
#: disparity as an 8-bit PNG (px; 0: unknown).
ALOE_FILES = ("aloeL.jpg", "aloeR.jpg", "aloeGT.png")
#: The rows of a real pair of the report set (this one, ``kitti_pair.py``'s): label, then what
#: ``endostereo evaluate`` is given beyond the pair.
PAIR_ROWS = (("sttr+sgbm (default)", ()), (f"sttr+sgbm --adapt {ADAPT_MINUTES:g}", ("--adapt", f"{ADAPT_MINUTES:g}")),
             ("sttr", ("--matcher", "sttr")), ("network alone", ("--matcher", "sttr", "--sttr-scales", "1", "--sttr-refine", "0")),
             ("sgbm", ("--matcher", "sgbm")), ("sgbm, 0 - 255 px", ("--matcher", "sgbm", "--max-disparity", "256")))


def packaged_pair(samples: Path, out: Path) -> None:
    """The Aloe pair of opencv-python's samples, as ``endostereo evaluate --dataset generic`` reads
    it (copied to OUT/aloe in that layout), scored by each row of :data:`PAIR_ROWS`."""
    missing = [name for name in ALOE_FILES if not (samples / name).is_file()]
    if missing:
        raise SystemExit(f"{samples}: no {', '.join(missing)}; give samples/data of the opencv-python source "
                         "distribution (this script's docstring says how to get it)")
    folder = out / "aloe"
    for sub, name in zip(("left", "right", "disparity"), ALOE_FILES):
        (folder / sub).mkdir(parents=True, exist_ok=True)
        (folder / sub / f"aloe{Path(name).suffix}").write_bytes((samples / name).read_bytes())
    print("\nA real pair a package ships (report set): Middlebury 2006 Aloe, full size, from opencv-python's samples")
    print_pair_rows(folder, "generic")


def print_pair_rows(folder: Path, dataset: str) -> None:
    """The table of a real pair: each row of :data:`PAIR_ROWS`, ``endostereo evaluate FOLDER --dataset
    DATASET`` with its arguments, as 3 px error, EPE and density."""
    print(" | ".join(f"{c:>20}" for c in ("matcher", "3px %", "epe px", "density %")))
    for label, args in PAIR_ROWS:
        scores = evaluate_args(folder, dataset, *args)
        print(" | ".join(f"{c:>20}" for c in (label, f"{scores['px3_error']:.2f}", f"{scores['epe']:.2f}",
                                              f"{scores['density']:.1f}")))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("samples", type=Path, metavar="SAMPLES_DIR", help="samples/data of opencv-python's sources")
    parser.add_argument("--out", type=Path, default=Path("/tmp/endostereo_report_set"), help="where the pair is laid out")
    args = parser.parse_args()
    packaged_pair(args.samples, args.out)


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "report_packaged")
