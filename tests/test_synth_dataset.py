"""SyntheticStereoDataset: training pairs with exact disparity and occlusion, reproducibly."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from endostereo.synth.dataset import Augmentation, SyntheticStereoDataset
from endostereo.synth.sensor import Effects

SIZE = (128, 96)


@pytest.fixture(scope="module")
def dataset():
    return SyntheticStereoDataset(size=SIZE, seed=5, length=6, pairs_per_scene=3)


def test_items_have_the_documented_keys_shapes_and_types(dataset):
    item = dataset[0]
    w, h = SIZE
    assert item["left"].shape == item["right"].shape == (h, w, 3) and item["left"].dtype == np.uint8
    for key in ("disp", "disp_right", "depth_mm"):
        assert item[key].shape == (h, w) and item[key].dtype == np.float32
    for key in ("occ_mask", "occ_mask_right", "instrument"):
        assert item[key].shape == (h, w) and item[key].dtype == bool
    assert (item["disp"] > 0).mean() > 0.99 and np.all(item["disp"] >= 0)
    assert 0.0 < item["occ_mask"].mean() < 0.5
    # depth = f B / d
    valid = item["disp"] > 0
    np.testing.assert_allclose(item["depth_mm"][valid], item["focal_px"] * item["baseline_mm"] / item["disp"][valid], rtol=1e-5)
    assert len(dataset) == 6
    with pytest.raises(IndexError):
        dataset[6]


def test_items_are_reproducible_and_differ(dataset):
    again = SyntheticStereoDataset(size=SIZE, seed=5, length=6, pairs_per_scene=3)
    a, b = dataset[4], again[4]
    assert all(np.array_equal(a[k], b[k]) for k in a)
    c = dataset[1]  # same scene, another instant and pose
    assert not np.array_equal(a["left"], c["left"])
    d = SyntheticStereoDataset(size=SIZE, seed=6, length=6, pairs_per_scene=3)[4]
    assert not np.array_equal(a["disp"], d["disp"])


def test_occlusion_masks_agree_with_left_right_check():
    item = SyntheticStereoDataset(size=SIZE, seed=2, length=1, effects=Effects.ideal(), augmentation=None)[0]
    h, w = item["disp"].shape
    col = np.round(np.arange(w)[None, :] - item["disp"]).astype(int)
    inside = (col >= 0) & (col < w)
    rows = np.repeat(np.arange(h)[:, None], w, 1)
    back = np.zeros_like(item["disp"])
    back[inside] = item["disp_right"][rows[inside], col[inside]]
    consistent = inside & (np.abs(back - item["disp"]) < 1.0)
    assert (consistent == ~item["occ_mask"]).mean() > 0.98
    # Ideal effects, no compression: the warped right view matches the left where visible.
    x = (np.arange(w)[None, :] - item["disp"]).astype(np.float32)
    warped = cv2.remap(item["right"].astype(np.float32), x, rows.astype(np.float32), cv2.INTER_LINEAR)
    error = np.abs(warped - item["left"]).mean(-1)
    assert np.median(error[~item["occ_mask"]]) < 1.0


def test_data_loader_batches(dataset):
    loader = torch.utils.data.DataLoader(dataset, batch_size=2, shuffle=False)
    batch = next(iter(loader))
    assert batch["left"].shape == (2, SIZE[1], SIZE[0], 3) and batch["left"].dtype == torch.uint8
    assert batch["occ_mask"].dtype == torch.bool and batch["focal_px"].shape == (2,)


def test_compression_changes_the_images_a_little():
    plain = SyntheticStereoDataset(size=SIZE, seed=3, length=1, augmentation=None)[0]
    jpeg = SyntheticStereoDataset(size=SIZE, seed=3, length=1,
                                  augmentation=Augmentation(smoke_probability=0, blur_probability=0, jpeg_quality=(50, 50)))[0]
    diff = np.abs(plain["left"].astype(float) - jpeg["left"]).mean()
    assert 0.2 < diff < 6.0
    assert np.array_equal(plain["disp"], jpeg["disp"])
