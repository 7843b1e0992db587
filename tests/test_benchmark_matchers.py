"""benchmarks/matchers.py's pixel scores: what a run dropped, counted against the ground truth of
a synthetic case, with an instrument's pixels left out of the tissue's share."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from endostereo.io.exr import write_exr
from tests.conftest import benchmark_script


def _bench():
    return benchmark_script("matchers")


def _case(tmp_path, with_instrument: bool):
    """A 4 x 10 frame: columns 0 - 1 occluded, 2 - 3 an instrument, 4 - 9 tissue at 50 mm. The run
    kept column 0 (occluded), column 2 (instrument) and columns 4 - 7 (tissue, 1 mm off)."""
    case, out = tmp_path / "case", tmp_path / "run"
    for folder in (case / "ground_truth" / "depth", case / "ground_truth" / "occlusion",
                   case / "ground_truth" / "instrument", out / "depth"):
        folder.mkdir(parents=True)
    truth = np.full((4, 10), 50.0, np.float32)
    occlusion = np.zeros((4, 10), np.uint8)
    occlusion[:, :2] = 255
    instrument = np.zeros((4, 10), np.uint8)
    instrument[:, 2:4] = 255
    depth = np.full((4, 10), np.nan, np.float32)
    depth[:, [0, 2, 4, 5, 6, 7]] = 51.0
    write_exr(case / "ground_truth" / "depth" / "000000.exr", truth)
    cv2.imwrite(str(case / "ground_truth" / "occlusion" / "000000.png"), occlusion)
    if with_instrument:
        cv2.imwrite(str(case / "ground_truth" / "instrument" / "000000.png"), instrument)
    write_exr(out / "depth" / "000000.exr", depth)
    return case, out


def test_tissue_kept_leaves_the_instruments_pixels_out(tmp_path):
    scores = _bench().pixel_scores(*_case(tmp_path, with_instrument=True), [0])
    assert scores["occ_drop"] == pytest.approx(0.5)  # column 1 of the occluded 0 - 1
    assert scores["vis_drop"] == pytest.approx(3 / 8)  # columns 3, 8, 9 of the visible 2 - 9
    assert scores["tissue_kept"] == pytest.approx(4 / 6)  # columns 4 - 7 of the tissue's 4 - 9
    assert scores["depth_err_mm"] == pytest.approx(1.0)


def test_without_instrument_masks_every_visible_pixel_is_tissue(tmp_path):
    scores = _bench().pixel_scores(*_case(tmp_path, with_instrument=False), [0])
    assert scores["tissue_kept"] == pytest.approx(1 - scores["vis_drop"]) == pytest.approx(5 / 8)


def test_instrument_counts_read_a_number_or_the_seed():
    bench = _bench()
    assert bench._instrument_count("2") == 2 and bench._instrument_count("seed") is None
    with pytest.raises(ValueError):
        bench._instrument_count("some")
