"""Flying-shapes pairs: their disparity and occlusion are exact and they are reproducible."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from endostereo.synth.shapes import ShapesStereoDataset, random_texture, render_shapes_pair

SIZE = (192, 128)


@pytest.fixture(scope="module")
def items():
    data = ShapesStereoDataset(size=SIZE, seed=5, length=12)
    return [data[i] for i in range(len(data))]


def test_items_have_the_documented_keys_shapes_and_types(items):
    w, h = SIZE
    for item in items:
        assert item["left"].shape == item["right"].shape == (h, w, 3) and item["left"].dtype == np.uint8
        for key in ("disp", "disp_right"):
            assert item[key].shape == (h, w) and item[key].dtype == np.float32
            assert np.isfinite(item[key]).all() and item[key].min() >= 0.0
        assert item["occ_mask"].dtype == bool and item["occ_mask_right"].dtype == bool
        assert item["disp"].max() <= 0.4 * w + 1e-3


def test_right_view_warped_with_the_disparity_reproduces_the_left(items):
    w, h = SIZE
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    for item in items:
        left, right = (item[k].astype(np.float32) for k in ("left", "right"))
        warped = cv2.remap(right, x - item["disp"], y, cv2.INTER_LINEAR)
        err = np.abs(warped - left).mean(axis=2)
        visible, occluded = ~item["occ_mask"], item["occ_mask"]
        # Visible pixels agree up to interpolation at texture edges (the warp back resamples a
        # second time, and dead-leaves textures are mostly edges); occluded ones do not.
        kernel = np.ones((3, 3), np.uint8)
        edges = (cv2.dilate(item["left"], kernel) - cv2.erode(item["left"], kernel)).max(axis=2) > 24
        assert np.median(err[visible]) < 1.0
        assert np.mean(err[visible & ~edges] < 4.0) > 0.9
        if occluded.sum() > 50:
            assert np.median(err[occluded]) > 5 * max(np.median(err[visible]), 0.5)


def test_occlusion_agrees_with_left_right_consistency(items):
    w, _ = SIZE
    for item in items:
        disp, disp_right = item["disp"], item["disp_right"]
        cols = np.arange(w)[None, :] - disp
        rows = np.arange(disp.shape[0])[:, None]
        inside = cols >= 0
        back = disp_right[rows, np.clip(np.round(cols).astype(int), 0, w - 1)]
        consistent = inside & (np.abs(back - disp) <= 1.0)
        visible = ~item["occ_mask"]
        assert consistent[visible].mean() > 0.99
        assert not inside[item["occ_mask"]].all() or (~consistent[item["occ_mask"]]).mean() > 0.95
        # The left image's left edge is seen by the right camera only where the disparity is 0.
        assert item["occ_mask"][:, 0][disp[:, 0] > 1].all()


def test_scenes_have_depth_edges_and_occlusions():
    rng = np.random.default_rng(0)
    item = render_shapes_pair(rng, SIZE, max_disparity_px=60.0, shapes=10)
    jumps = np.abs(np.diff(item["disp"], axis=1)) > 2
    assert jumps.sum() > 50 and item["occ_mask"].mean() > 0.02


def test_same_index_same_pair_other_index_other_pair():
    a, b = ShapesStereoDataset(size=SIZE, seed=1), ShapesStereoDataset(size=SIZE, seed=1)
    assert np.array_equal(a[3]["left"], b[3]["left"]) and np.array_equal(a[3]["disp"], b[3]["disp"])
    assert not np.array_equal(a[3]["left"], a[4]["left"])
    assert not np.array_equal(ShapesStereoDataset(size=SIZE, seed=2)[3]["left"], a[3]["left"])
    with pytest.raises(IndexError):
        a[len(a)]


def test_textures_are_textured():
    rng = np.random.default_rng(2)
    for _ in range(10):
        tex = random_texture(rng, 64, 64)
        assert tex.shape == (64, 64, 3) and np.isfinite(tex).all()
        assert tex.std() > 0.01


def test_dead_leaves_cover_the_view_with_many_sharp_edged_leaves():
    from endostereo.synth.shapes import _dead_leaves

    rng = np.random.default_rng(4)
    tex = _dead_leaves(rng, 128, 192)
    assert tex.shape == (128, 192, 3) and tex.dtype == np.float32
    assert tex.min() >= 0.0 and tex.max() <= 1.0
    # Covered about three times over: leaves of many colours, little background left.
    colours = np.unique(np.round(tex * 15).reshape(-1, 3), axis=0)
    assert len(colours) > 200
    # Colour edges everywhere, at every scale: a large share of pixels sit at a sharp edge, and
    # large leaves leave flat areas too.
    step = np.abs(np.diff(tex, axis=1)).max(axis=2)
    assert 0.05 < np.mean(step > 0.15) < 0.6
    assert np.mean(step < 0.01) > 0.2
    assert not np.array_equal(tex, _dead_leaves(np.random.default_rng(5), 128, 192))


def test_random_textures_stay_in_their_range_and_mix_photos_dead_leaves_and_plain_colours(monkeypatch):
    import endostereo.synth.shapes as shapes

    calls = {"photo": 0, "leaves": 0}

    def counted(kind, real):
        def texture(rng, h, w):
            calls[kind] += 1
            return real(rng, h, w)
        return texture

    monkeypatch.setattr(shapes, "photo_texture", counted("photo", shapes.photo_texture))
    monkeypatch.setattr(shapes, "_dead_leaves", counted("leaves", shapes._dead_leaves))
    rng = np.random.default_rng(7)
    plain = 0
    for _ in range(200):
        before = dict(calls)
        tex = random_texture(rng, 48, 64)
        assert tex.min() >= 0.0 and tex.max() <= 1.75
        # Plain: no detail once the shading ramp (a plane per channel) is taken out.
        y, x = np.mgrid[0:48, 0:64]
        design = np.stack([np.ones(48 * 64), x.ravel(), y.ravel()], axis=1)
        residual = [np.linalg.lstsq(design, tex[..., c].ravel(), rcond=None)[1] for c in range(3)]
        if calls == before:  # neither a photo nor dead leaves
            plain += bool(np.sqrt(np.sum(residual) / (3 * 48 * 64)) < 0.01)
    # Shares of 200 draws: PHOTO_SHARE 0.35, DEAD_LEAVES_SHARE 0.3, PLAIN_SHARE 0.1.
    assert 50 <= calls["photo"] <= 90 and 40 <= calls["leaves"] <= 80 and 8 <= plain <= 35
