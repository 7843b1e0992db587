"""benchmarks/packaged_pair.py: Middlebury's classic pairs, stored as their archives store them, are
laid out so that ``endostereo evaluate --dataset generic`` reads their disparities in px. Small
synthetic files in the archives' names only; the real pairs are never needed."""
from __future__ import annotations

import importlib.util
import sys

import cv2
import numpy as np
import pytest

from endostereo.train.datasets import FolderStereoDataset
from tests.conftest import REPO


def _bench():
    name = "packaged_pair_bench"
    if name not in sys.modules:
        sys.path.insert(0, str(REPO / "benchmarks"))  # it imports report_set beside it
        spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / "packaged_pair.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def _views(folder, left, right):
    folder.mkdir(parents=True)
    view = np.random.default_rng(0).integers(0, 255, (12, 16, 3), dtype=np.uint8)
    cv2.imwrite(str(folder / left), view)
    cv2.imwrite(str(folder / right), view)


def test_tsukuba_x16_and_cones_x4_disparities_read_back_in_px(tmp_path):
    source = tmp_path / "archive"
    _views(source / "tsukuba", "scene1.row3.col3.ppm", "scene1.row3.col4.ppm")
    tsukuba = np.full((12, 16), 80, np.uint8)  # 5 px at Middlebury 2001's x 16
    tsukuba[:2] = 0
    tsukuba[5, 7] = 224  # 14 px
    cv2.imwrite(str(source / "tsukuba" / "truedisp.row3.col3.pgm"), tsukuba)
    _views(source / "cones", "im2.png", "im6.png")
    cones = np.full((12, 16), 211, np.uint8)  # 52.75 px at the 2003 quarter size's x 4
    cones[:, 0] = 0
    cv2.imwrite(str(source / "cones" / "disp2.png"), cones)
    found = _bench().middlebury_folders(source, tmp_path / "out")
    assert [name for name, _ in found] == ["Tsukuba", "Cones"]  # Teddy is not there
    tsukuba_px = FolderStereoDataset(found[0][1], "generic")[0]
    assert tsukuba_px.disp[5, 7] == 14.0 and (tsukuba_px.disp[2:5] == 5.0).all()
    assert not tsukuba_px.valid[:2].any() and tsukuba_px.valid[2:].all()
    cones_px = FolderStereoDataset(found[1][1], "generic")[0]
    assert (cones_px.disp[:, 1:] == 52.75).all() and not cones_px.valid[:, 0].any()
    assert cones_px.left.shape == (12, 16, 3)


def test_a_folder_without_any_of_the_pairs_is_named(tmp_path):
    (tmp_path / "teddy").mkdir()
    (tmp_path / "teddy" / "im2.png").write_bytes(b"")  # a pair needs all three files
    with pytest.raises(SystemExit, match=str(tmp_path)) as refused:
        _bench().middlebury_folders(tmp_path, tmp_path / "out")
    assert "teddy/disp2.png" in str(refused.value)
