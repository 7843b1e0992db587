"""benchmarks/instruments_masks.py: frames and a data set's masks pair up by the last number in
their names, class ids or non-zero pixels are instrument, and a missing or mis-sized mask is named.
Small synthetic images only; the data sets are never needed."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from endostereo.errors import InputError
from tests.conftest import benchmark_script


def _bench():
    return benchmark_script("instruments_masks")


def _write(folder, name, image):
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / name), image)


def test_frames_pair_with_masks_by_their_last_number_and_class_ids_pick_instruments(tmp_path):
    frames, masks = tmp_path / "frames", tmp_path / "masks"
    for n in (561, 563):
        _write(frames, f"frame_{n}_endo.png", np.full((6, 8, 3), n % 256, np.uint8))
        ids = np.full((6, 8, 3), 21, np.uint8)  # tissue class
        ids[1, 2] = 31 if n == 561 else 32  # grasper / L-hook
        ids[4, 4] = 255  # a border line, not an instrument
        _write(masks, f"frame_{n}_endo_watershed_mask.png", ids)
    pairs = _bench().read_set(frames, masks, (31, 32))
    assert [name for name, _, _ in pairs] == ["frame_561_endo.png", "frame_563_endo.png"]
    for _, rgb, truth in pairs:
        assert rgb.shape == (6, 8, 3) and truth.sum() == 1 and truth[1, 2]
    nonzero = _bench().read_set(frames, masks, None)  # every non-zero pixel is instrument
    assert all(truth.all() for _, _, truth in nonzero)


def test_a_missing_or_mis_sized_mask_is_named(tmp_path):
    frames, masks = tmp_path / "frames", tmp_path / "masks"
    _write(frames, "video01_000012_frame.png", np.zeros((6, 8, 3), np.uint8))
    _write(masks, "video01_000013_mask.png", np.zeros((6, 8), np.uint8))
    with pytest.raises(InputError, match="video01_000012_frame.png: no mask .* ends in 12"):
        _bench().read_set(frames, masks, None)
    _write(masks, "video01_000012_mask.png", np.zeros((5, 8), np.uint8))
    with pytest.raises(InputError, match="video01_000012_mask.png is 8x5 px but its frame"):
        _bench().read_set(frames, masks, None)


def test_scores_leave_the_black_beyond_a_field_stop_out_of_the_tissue():
    class Fixed:
        def __init__(self, mask):
            self.mask = mask

        def segment(self, _rgb):
            return self.mask

    rgb = np.full((10, 20, 3), (190, 70, 60), np.uint8)
    rgb[:, :5] = 0  # a field stop's black down the left side, both left corners
    truth = np.zeros((10, 20), bool)
    truth[4:6, 5:15] = True  # 20 instrument pixels
    mask = truth.copy()
    mask[4:6, 15:20] = True  # 10 tissue pixels masked
    mask[0, 0] = True  # and one pixel of the black: wrong, but no tissue
    s = _bench().scores(Fixed(mask), [("f", rgb, truth)])
    assert s["recall"] == 1.0 and s["IoU"] == round(20 / 31, 4)
    assert s["tissue wrong"] == round(11 / (10 * 15 - 20), 4)  # the view's 150 pixels less the instrument


def test_more_priors_add_a_row_each_after_the_default_ones():
    bench = _bench()
    assert bench.rows([]) == list(bench.ROWS)
    extra = bench.rows(["saturation+regions+colour", "none", bench.DEFAULT_PRIOR])
    assert extra == list(bench.ROWS) + [("saturation+regions+colour", "saturation+regions+colour", True)]
