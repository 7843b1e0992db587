"""The instrument segmenter on real frames that come with a data set's own instrument masks.

    python3 benchmarks/instruments_masks.py --set NAME FRAMES_DIR MASKS_DIR VALUES [--set ...]
        [--segmenter default|FILE] [--segmenter-prior PRIOR ...] [--results-name instruments_masks]

Each ``--set`` is one folder of frames and one of their masks, paired by the last number in each file
name (``frame_561_endo.png`` and ``frame_561_endo_watershed_mask.png``; ``video01_000012_frame.png``
and ``video01_000012_mask.png``). With VALUES ``nonzero`` a mask pixel is instrument where it is
non-zero in any channel, as ``--instrument-masks DIR`` reads masks; with class ids (``31,32``:
CholecSeg8k's grasper and L-hook) where its first channel holds one of them. A frame without a
mask, or a mask of another size, is refused, naming the file.

Every frame is segmented whole, as ``reconstruct`` hands the segmenter a left frame, with the
segmenter's default prior (and with it taking the frame's border alone as the border, not a field
stop's edge) and with none (``--segmenter-prior``: rows for other priors too); pooled over each set's pixels: IoU, recall and tissue wrong, the share
of the view's other pixels masked (the black beyond a field stop is left out of that share, and a
mask pixel there counts as wrong). The frames used for docs/instruments.md are public samples of
cholecystectomy data sets that their repositories ship (docs/instruments.md, "Laparoscopic frames
with their data sets' masks", says where and which choice they decided).
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

import cv2
import numpy as np

from endostereo.errors import InputError
from endostereo.instruments.masks import instrument_pixels
from endostereo.instruments.priors import DEFAULT_PRIOR, PRIORS
from endostereo.instruments.segmenter import InstrumentSegmenter
from endostereo.instruments.view import field_stop
from endostereo.io.images import read_rgb

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: The rows of each set: label, the segmenter's prior, whether the field stop's edge is its border.
ROWS = ((DEFAULT_PRIOR, DEFAULT_PRIOR, True), (f"{DEFAULT_PRIOR}, the frame's border alone", DEFAULT_PRIOR, False),
        ("none", "none", True))


def rows(priors: list[str]) -> list[tuple[str, str, bool]]:
    """:data:`ROWS`, then a row (the field stop's edge as border) for each of ``priors`` not in them."""
    return list(ROWS) + [(p, p, True) for p in priors if p not in {row[1] for row in ROWS}]


def _number(path: Path) -> int | None:
    found = re.findall(r"\d+", path.stem)
    return int(found[-1]) if found else None


def _images(folder: Path) -> dict[int, Path]:
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    by_number: dict[int, Path] = {}
    for path in sorted(folder.iterdir()):
        number = _number(path)
        if path.suffix.lower() not in IMAGE_SUFFIXES or number is None:
            continue
        if number in by_number:
            raise InputError(f"{path} and {by_number[number]} both end in the number {number}")
        by_number[number] = path
    if not by_number:
        raise InputError(f"{folder}: no numbered images ({', '.join(IMAGE_SUFFIXES)})")
    return by_number


def instrument_truth(mask: np.ndarray, values: tuple[int, ...] | None) -> np.ndarray:
    """H x W bool instrument pixels of a mask image (H x W or H x W x C): as ``--instrument-masks DIR``
    reads them (non-zero in any colour channel), or with ``values`` one of them in the first channel."""
    if values:
        return np.isin(mask if mask.ndim == 2 else mask[..., 0], values)
    return instrument_pixels(mask)


def read_set(frames_dir: Path, masks_dir: Path, values: tuple[int, ...] | None) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, H x W x 3 uint8 RGB frame, H x W bool instrument truth) of every frame in ``frames_dir``."""
    frames, masks = _images(frames_dir), _images(masks_dir)
    pairs = []
    for number, frame_path in frames.items():
        if number not in masks:
            raise InputError(f"{frame_path}: no mask in {masks_dir} whose name ends in {number}")
        rgb = read_rgb(frame_path)
        mask = cv2.imread(str(masks[number]), cv2.IMREAD_UNCHANGED)
        if mask is None:
            raise InputError(f"{masks[number]}: cannot read the mask")
        if mask.shape[:2] != rgb.shape[:2]:
            raise InputError(f"{masks[number]} is {mask.shape[1]}x{mask.shape[0]} px but its frame {frame_path.name} "
                             f"is {rgb.shape[1]}x{rgb.shape[0]} px")
        pairs.append((frame_path.name, rgb, instrument_truth(mask, values)))
    return pairs


def scores(segmenter: InstrumentSegmenter, pairs: list[tuple[str, np.ndarray, np.ndarray]]) -> dict:
    """Pooled IoU, recall and tissue wrong of ``segmenter`` over ``pairs``. Tissue is the view's
    pixels that are not instrument: the black beyond a field stop
    (:func:`~endostereo.instruments.view.field_stop`) is neither, whether or not the segmenter
    looks for one, and a mask pixel there counts as wrong."""
    hit = missed = wrong = tissue = 0
    for _, rgb, truth in pairs:
        mask = segmenter.segment(rgb)
        stop = field_stop(rgb)
        view = np.ones_like(truth) if stop is None else ~stop.outside
        hit += int(np.count_nonzero(mask & truth))
        missed += int(np.count_nonzero(~mask & truth))
        wrong += int(np.count_nonzero(mask & ~truth))
        tissue += int(np.count_nonzero(~truth & view))
    share = lambda a, b: round(a / b, 4) if b else None  # noqa: E731
    return {"IoU": share(hit, hit + missed + wrong), "recall": share(hit, hit + missed),
            "tissue wrong": share(wrong, tissue)}


def _values(text: str) -> tuple[int, ...] | None:
    """None for ``nonzero``, else the class ids of ``V,V,...``."""
    if text == "nonzero":
        return None
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise SystemExit(f"--set: VALUES is nonzero or integers separated by commas, got {text!r}") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--set", nargs=4, action="append", required=True,
                        metavar=("NAME", "FRAMES_DIR", "MASKS_DIR", "VALUES"),
                        help="a set of frames and their masks; VALUES: nonzero, or the instrument class ids (repeatable)")
    parser.add_argument("--segmenter", default="default", metavar="default|FILE")
    parser.add_argument("--segmenter-prior", nargs="+", default=[], choices=PRIORS, metavar="PRIOR",
                        help=f"more priors to score, a row each ({', '.join(PRIORS)})")
    args = parser.parse_args()
    print("\nThe instrument segmenter on real frames with their data sets' masks (report set)")
    print(" | ".join(f"{c:>18}" for c in ("set", "frames", "prior", "IoU", "recall", "tissue wrong")))
    for name, frames_dir, masks_dir, values in args.set:
        pairs = read_set(Path(frames_dir), Path(masks_dir), _values(values))
        for label, prior, field_stop in rows(args.segmenter_prior):
            s = scores(InstrumentSegmenter.load(args.segmenter, prior=prior, field_stop=field_stop), pairs)
            print(" | ".join(f"{c:>18}" for c in (name, len(pairs), label,
                                                  *(f"{s[k]:.4f}" for k in ("IoU", "recall", "tissue wrong")))))


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "instruments_masks")
