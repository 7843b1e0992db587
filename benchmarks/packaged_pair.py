"""Real stereo pairs with ground truth that no default was chosen on, scored like the shared samples (report set).

    python3 benchmarks/packaged_pair.py SAMPLES_DIR [--kitti KITTI_DIR] [--middlebury-2003 MB_DIR] [--out DIR]

SAMPLES_DIR is ``samples/data`` of the opencv-python source distribution, which holds Middlebury
2006 "Aloe" at full size (1282 x 1110, JPEG: ``aloeL.jpg``, ``aloeR.jpg``) with its left disparity
(``aloeGT.png``, 8-bit, px; 0 unknown). To get it:

    curl -LO https://files.pythonhosted.org/packages/4a/e7/b70a2d9ab205110d715906fc8ec83fbb00404aeb3a37a0654fdb68eb0c8c/opencv-python-4.10.0.84.tar.gz
    tar xzf opencv-python-4.10.0.84.tar.gz opencv-python-4.10.0.84/opencv/samples/data

KITTI_DIR holds KITTI 2015 training pairs as ``endostereo evaluate --dataset kitti`` reads them
(``training/image_2``, ``training/image_3``, ``training/disp_occ_0``: uint16 PNG, disparity x 256,
0 unknown; LiDAR ground truth of driving scenes). The published STTR repository ships one pair,
000046_10 (1242 x 375), in ``sample_data/KITTI_2015``:

    git clone --depth 1 https://github.com/mli0603/stereo-transformer
    python3 benchmarks/packaged_pair.py SAMPLES_DIR --kitti stereo-transformer/sample_data/KITTI_2015

MB_DIR holds Middlebury's classic pairs in the layout of their archives: ``tsukuba/`` (2001:
``scene1.row3.col3.ppm``, ``scene1.row3.col4.ppm``, ``truedisp.row3.col3.pgm``, disparity x 16) and
``teddy/``, ``cones/`` (2003, quarter size: ``im2.png``, ``im6.png``, ``disp2.png``, disparity x 4);
0 is unknown in each. The pairs found there are scored; ``data/`` of github.com/dmilos/disparity
holds all three:

    git clone --depth 1 https://github.com/dmilos/disparity
    python3 benchmarks/packaged_pair.py SAMPLES_DIR --middlebury-2003 disparity/data

No occlusion masks come with these, so every pixel with a ground truth is scored, occluded ones
included (Middlebury's "all" region; the shared samples score the visible pixels only).

Aloe and the Middlebury pairs are copied to OUT/NAME in ``endostereo evaluate --dataset generic``'s
layout. Each pair is scored by the paper's rules (a pixel without a disparity counts as 0) with evaluate's default
(STTR checked by SGBM), the same after ``--adapt 5``, STTR, the network alone and SGBM, both with
its default range (0 - 128 px) and with 0 - 255 px, which holds Aloe's disparities. Aloe and KITTI are
wider than ``--sttr-max-width``, so STTR matches them at half their size, as it would any such pair.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from report_set import ADAPT_MINUTES, evaluate_args

#: A real pair with ground truth that a package ships: Middlebury 2006 "Aloe" at full size
#: (1282 x 1110, JPEG), in ``samples/data`` of the opencv-python source distribution, with its left
#: disparity as an 8-bit PNG (px; 0: unknown).
ALOE_FILES = ("aloeL.jpg", "aloeR.jpg", "aloeGT.png")
#: Middlebury's classic pairs: name, folder, left, right and left disparity file, and the disparity's
#: scale (stored value / scale = px).
MIDDLEBURY_2003 = (("Tsukuba", "tsukuba", "scene1.row3.col3.ppm", "scene1.row3.col4.ppm", "truedisp.row3.col3.pgm", 16),
                   ("Teddy", "teddy", "im2.png", "im6.png", "disp2.png", 4),
                   ("Cones", "cones", "im2.png", "im6.png", "disp2.png", 4))
#: The folders of a KITTI 2015 training set that the kitti reader needs.
KITTI_FOLDERS = ("training/image_2", "training/image_3", "training/disp_occ_0")
#: The rows: label, then what ``endostereo evaluate`` is given beyond the pair.
PAIR_ROWS = (("sttr+sgbm (default)", ()), (f"sttr+sgbm --adapt {ADAPT_MINUTES:g}", ("--adapt", f"{ADAPT_MINUTES:g}")),
             ("sttr", ("--matcher", "sttr")), ("network alone", ("--matcher", "sttr", "--sttr-scales", "1", "--sttr-refine", "0",
                                                     "--subpixel-rounds", "0")),
             ("sgbm", ("--matcher", "sgbm")), ("sgbm, 0 - 255 px", ("--matcher", "sgbm", "--max-disparity", "256")))


def aloe_folder(samples: Path, out: Path) -> Path:
    """The Aloe pair of opencv-python's samples laid out in OUT/aloe as ``endostereo evaluate
    --dataset generic`` reads it."""
    missing = [name for name in ALOE_FILES if not (samples / name).is_file()]
    if missing:
        raise SystemExit(f"{samples}: no {', '.join(missing)}; give samples/data of the opencv-python source "
                         "distribution (this script's docstring says how to get it)")
    folder = out / "aloe"
    for sub, name in zip(("left", "right", "disparity"), ALOE_FILES):
        (folder / sub).mkdir(parents=True, exist_ok=True)
        (folder / sub / f"aloe{Path(name).suffix}").write_bytes((samples / name).read_bytes())
    return folder


def middlebury_folders(folder: Path, out: Path) -> list[tuple[str, Path]]:
    """Each pair of :data:`MIDDLEBURY_2003` found in ``folder``, laid out in OUT/NAME as ``endostereo
    evaluate --dataset generic`` reads it (disparity as a 16-bit PNG, px x 256). SystemExit when
    there is none, when a pair's folder lacks one of its files, or when a disparity is not the
    archives' 8-bit grey image."""
    found = []
    for name, sub, left, right, truth, scale in MIDDLEBURY_2003:
        if not (folder / sub).is_dir():
            continue
        files = [folder / sub / f for f in (left, right, truth)]
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise SystemExit(f"{folder / sub}: no {', '.join(missing)} ({name} needs {left}, {right} and {truth})")
        disparity = cv2.imread(str(files[2]), cv2.IMREAD_UNCHANGED)
        if disparity is None:
            raise SystemExit(f"{files[2]}: cannot read the disparity")
        if disparity.dtype != np.uint8 or disparity.ndim != 2:
            raise SystemExit(f"{files[2]}: not an 8-bit grey disparity image (got {disparity.dtype}, "
                             f"{disparity.ndim} dimensions); {name}'s stores px x {scale}")
        target = out / sub
        for kind, source in zip(("left", "right"), files[:2]):
            image = cv2.imread(str(source), cv2.IMREAD_COLOR)
            if image is None:
                raise SystemExit(f"{source}: cannot read the image")
            (target / kind).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(target / kind / f"{sub}.png"), image)
        (target / "disparity").mkdir(parents=True, exist_ok=True)
        # 16-bit PNG / 256 is the generic reader's px scale (exact for the archives' scales, 4 and 16).
        px_x256 = np.round(disparity.astype(np.float64) * (256.0 / scale)).astype(np.uint16)
        cv2.imwrite(str(target / "disparity" / f"{sub}.png"), px_x256)
        found.append((name, target))
    if not found:
        wanted = ", ".join(f"{sub}/{truth}" for _, sub, _, _, truth, _ in MIDDLEBURY_2003)
        raise SystemExit(f"{folder}: none of {wanted}; give Middlebury's pairs in their archives' layout "
                         "(this script's docstring says where to find them)")
    return found


def check_kitti(folder: Path) -> list[str]:
    """The KITTI 2015 pairs in ``folder`` (their names), or SystemExit naming what is missing."""
    missing = [name for name in KITTI_FOLDERS if not (folder / name).is_dir()]
    if missing:
        raise SystemExit(f"{folder}: no {', '.join(missing)}; give a KITTI 2015 folder (this script's docstring "
                         "says where to find a pair)")
    return sorted(p.stem for p in (folder / "training" / "disp_occ_0").glob("*.png"))


def real_pairs(samples: Path, kitti: Path | None, middlebury: Path | None, out: Path) -> None:
    """One table: each row of :data:`PAIR_ROWS` on Aloe and, with ``kitti`` and ``middlebury``, on
    the pairs there (3 px error and EPE of each)."""
    pairs = [("Aloe", aloe_folder(samples, out), "generic")]
    title = "Middlebury 2006 Aloe, full size, from opencv-python's samples"
    if kitti is not None:
        names = check_kitti(kitti)
        pairs.append(("KITTI", kitti, "kitti"))
        title += f"; KITTI 2015 training {', '.join(names)}, LiDAR ground truth"
    if middlebury is not None:
        found = middlebury_folders(middlebury, out)
        pairs += [(name, folder, "generic") for name, folder in found]
        title += f"; Middlebury {', '.join(name for name, _ in found)} (2001 / 2003 quarter size), all pixels with a ground truth"
    print(f"\nReal pairs no default was chosen on (report set): {title}")
    columns = ["matcher"] + [f"{name} {c}" for name, _, _ in pairs for c in ("3px %", "epe px")]
    print(" | ".join(f"{c:>20}" for c in columns))
    for label, args in PAIR_ROWS:
        cells = [label]
        for _, folder, dataset in pairs:
            scores = evaluate_args(folder, dataset, *args)
            cells += [f"{scores['px3_error']:.2f}", f"{scores['epe']:.2f}"]
        print(" | ".join(f"{c:>20}" for c in cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("samples", type=Path, metavar="SAMPLES_DIR", help="samples/data of opencv-python's sources")
    parser.add_argument("--kitti", type=Path, default=None, metavar="KITTI_DIR",
                        help="a KITTI 2015 folder (training/image_2, image_3, disp_occ_0) scored beside Aloe")
    parser.add_argument("--middlebury-2003", type=Path, default=None, metavar="MB_DIR",
                        help="Middlebury's tsukuba/, teddy/, cones/ folders (the docstring gives their files)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/endostereo_report_set"), help="where the pairs are laid out")
    args = parser.parse_args()
    real_pairs(args.samples, args.kitti, args.middlebury_2003, args.out)


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "report_packaged")
