"""A real KITTI 2015 driving pair with LiDAR ground truth, scored like the shared samples (report set).

    python3 benchmarks/kitti_pair.py KITTI_DIR

KITTI_DIR holds KITTI 2015 training pairs as ``endostereo evaluate --dataset kitti`` reads them
(``training/image_2``, ``training/image_3``, ``training/disp_occ_0``: uint16 PNG, disparity x 256,
0 unknown). No default was chosen on them. The published STTR repository ships one such pair,
000046_10 (1242 x 375), in ``sample_data/KITTI_2015``; to get it:

    git clone --depth 1 https://github.com/mli0603/stereo-transformer
    python3 benchmarks/kitti_pair.py stereo-transformer/sample_data/KITTI_2015

Every pair in KITTI_DIR is scored by the paper's rules (a pixel without a disparity counts as 0),
by each row of ``packaged_pair.PAIR_ROWS``: evaluate's default (STTR checked by SGBM), the same after
``--adapt 5``, STTR, the network alone and SGBM, with its default range (0 - 128 px) and with one
that holds KITTI's disparities (0 - 255 px). A 1242 px wide pair is wider than
``--sttr-max-width``, so STTR matches it at half its size, as it would any such pair.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from packaged_pair import print_pair_rows

#: The folders of a KITTI 2015 training set that the kitti reader needs.
KITTI_FOLDERS = ("training/image_2", "training/image_3", "training/disp_occ_0")


def kitti_pairs(folder: Path) -> None:
    """Each row of ``packaged_pair.PAIR_ROWS`` on the KITTI 2015 pairs in ``folder``: 3 px error, EPE, density."""
    missing = [name for name in KITTI_FOLDERS if not (folder / name).is_dir()]
    if missing:
        raise SystemExit(f"{folder}: no {', '.join(missing)}; give a KITTI 2015 folder (this script's docstring "
                         "says where to find a pair)")
    pairs = sorted(p.stem for p in (folder / "training" / "disp_occ_0").glob("*.png"))
    print(f"\nA real driving pair (report set): KITTI 2015 training {', '.join(pairs)}, LiDAR ground truth")
    print_pair_rows(folder, "kitti")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("kitti", type=Path, metavar="KITTI_DIR", help="a KITTI 2015 folder (training/...)")
    kitti_pairs(parser.parse_args().kitti)


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "report_kitti")
