"""benchmarks/packaged_pair.py: Middlebury's classic pairs, stored as their archives store them, are
laid out so that ``endostereo evaluate --dataset generic`` reads their disparities in px. Small
synthetic files in the archives' names only; the real pairs are never needed."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from endostereo.train.datasets import FolderStereoDataset
from tests.conftest import benchmark_script


def _bench():
    return benchmark_script("packaged_pair")


def _views(folder, left, right, seed):
    """Two different random views in the archives' names; returns them as RGB."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    views = [rng.integers(0, 255, (12, 16, 3), dtype=np.uint8) for _ in range(2)]
    for name, view in zip((left, right), views):
        cv2.imwrite(str(folder / name), view)
    return [v[..., ::-1] for v in views]  # written as BGR, read back as RGB


def test_tsukuba_x16_and_teddy_x4_disparities_read_back_in_px_with_their_own_views(tmp_path):
    source = tmp_path / "archive"
    tsukuba_views = _views(source / "tsukuba", "scene1.row3.col3.ppm", "scene1.row3.col4.ppm", 0)
    tsukuba = np.full((12, 16), 80, np.uint8)  # 5 px at Middlebury 2001's x 16
    tsukuba[:2] = 0
    tsukuba[5, 7] = 224  # 14 px
    cv2.imwrite(str(source / "tsukuba" / "truedisp.row3.col3.pgm"), tsukuba)
    teddy_views = _views(source / "teddy", "im2.png", "im6.png", 1)
    teddy = np.full((12, 16), 211, np.uint8)  # 52.75 px at the 2003 quarter size's x 4
    teddy[:, 0] = 0
    cv2.imwrite(str(source / "teddy" / "disp2.png"), teddy)
    found = _bench().middlebury_folders(source, tmp_path / "out")
    assert [name for name, _ in found] == ["Tsukuba", "Teddy"]  # no cones/ folder: Cones is left out
    tsukuba_px = FolderStereoDataset(found[0][1], "generic")[0]
    assert tsukuba_px.disp[5, 7] == 14.0 and (tsukuba_px.disp[2:5] == 5.0).all()
    assert not tsukuba_px.valid[:2].any() and tsukuba_px.valid[2:].all()
    teddy_px = FolderStereoDataset(found[1][1], "generic")[0]
    assert (teddy_px.disp[:, 1:] == 52.75).all() and not teddy_px.valid[:, 0].any()
    # Left stays left: im2 (col3) is the view the ground truth belongs to, im6 (col4) the right one.
    for sample, (left, right) in ((tsukuba_px, tsukuba_views), (teddy_px, teddy_views)):
        assert np.array_equal(sample.left, left) and np.array_equal(sample.right, right)


def test_a_folder_without_any_of_the_pairs_is_named(tmp_path):
    (tmp_path / "elsewhere").mkdir()
    with pytest.raises(SystemExit, match=str(tmp_path)) as refused:
        _bench().middlebury_folders(tmp_path, tmp_path / "out")
    assert "teddy/disp2.png" in str(refused.value)


def test_a_pair_missing_a_file_is_refused_naming_it(tmp_path):
    _views(tmp_path / "cones", "im2.png", "im6.png", 2)
    with pytest.raises(SystemExit, match="no disp2.png") as refused:
        _bench().middlebury_folders(tmp_path, tmp_path / "out")
    assert str(tmp_path / "cones") in str(refused.value)


def test_a_disparity_that_is_not_8_bit_grey_is_refused(tmp_path):
    _views(tmp_path / "teddy", "im2.png", "im6.png", 3)
    cv2.imwrite(str(tmp_path / "teddy" / "disp2.png"), np.full((12, 16), 900, np.uint16))
    with pytest.raises(SystemExit, match="not an 8-bit grey disparity image"):
        _bench().middlebury_folders(tmp_path, tmp_path / "out")
