"""Stereo datasets with ground truth, in the layouts they are published in.

Every dataset yields :class:`StereoSample` items: a rectified RGB pair, the left disparity with a
validity mask, and the left (and, when known, right) occlusion masks. Folder readers:

* ``sceneflow``: Scene Flow (FlyingThings3D / Driving / Monkaa) - a flat folder ``left.png,
  right.png, disparity_left.pfm [, disparity_right.pfm, occlusion_left.png, occlusion_right.png]``
  or the official tree (``frames_cleanpass/**/left/*.png`` with ``disparity/**/left/*.pfm``).
* ``middlebury``: Middlebury 2014 scene folders (``im0.png, im1.png, disp0GT.pfm [, disp1GT.pfm],
  mask0nocc.png``: 255 visible, 128 occluded, 0 unknown; ``inf`` = unknown disparity).
* ``kitti``: KITTI 2015 ``training/image_2``, ``image_3``, ``disp_occ_0`` (uint16 / 256, 0 = none).
* ``scared``: SCARED keyframes as the published STTR preprocessing leaves them: ``left.png,
  right.png, occlusion_left.png`` (128 occluded, 255 visible with ground truth, 0 none) and
  optionally ``disparity*.tiff`` / ``.pfm`` / ``.exr``.
* ``generic``: ``left/``, ``right/``, ``disparity/`` (PFM, EXR, TIFF float or 16-bit PNG / 256),
  optional ``disparity_right/`` and ``occlusion/`` (non-zero = occluded).

Where a dataset has both disparities but no occlusion masks, occlusion is derived by a
left-right consistency check (:func:`occlusion_from_disparities`).

Training draws its items from :func:`training_dataset`: random crops (:class:`Cropped`) of the
synthetic scenes, the flying shapes or one of these folders, in a resumable order (:class:`FromStep`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from torch.utils.data import Dataset, Sampler

from endostereo.errors import InputError
from endostereo.io.exr import read_exr
from endostereo.io.images import read_rgb
from endostereo.io.pfm import read_pfm
from endostereo.synth.dataset import SyntheticStereoDataset
from endostereo.synth.shapes import ShapesStereoDataset
from endostereo.train.augment import random_crop

DATASETS = ("sceneflow", "middlebury", "kitti", "scared", "generic")


@dataclass
class StereoSample:
    """One rectified pair with ground truth.

    Attributes:
        name: identifier (scene or file stem).
        left, right: H x W x 3 uint8 RGB.
        disp: H x W float32 left disparity, px; 0 where unknown (see ``valid``).
        valid: H x W bool, pixels with a disparity or an occlusion label (scored pixels).
        occ_mask: H x W bool, left pixels occluded in the right image.
        disp_right, occ_mask_right: the same for the right image, or None.
    """

    name: str
    left: np.ndarray
    right: np.ndarray
    disp: np.ndarray
    valid: np.ndarray
    occ_mask: np.ndarray
    disp_right: np.ndarray | None = None
    occ_mask_right: np.ndarray | None = None


def read_disparity(path: Path) -> np.ndarray:
    """H x W float32 disparity from PFM, EXR, float TIFF or 16-bit PNG (value / 256)."""
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        return read_pfm(path)
    if suffix == ".exr":
        return read_exr(path)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"{path}: cannot read disparity")
    if image.dtype == np.uint16:
        return image.astype(np.float32) / 256.0
    return image.astype(np.float32)


def occlusion_from_disparities(disp_left: np.ndarray, disp_right: np.ndarray, tolerance_px: float = 1.0
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Occlusion of both views from a left-right consistency check of their disparities.

    A left pixel x is occluded when x - d_L(x) leaves the image or the right disparity found
    there differs from d_L(x) by more than ``tolerance_px``; the right view likewise with
    x + d_R(x). Pixels without disparity (<= 0 or not finite) are not compared.

    Returns:
        (occ_left, occ_right), H x W bool each.
    """
    def one_side(src: np.ndarray, dst: np.ndarray, sign: float) -> np.ndarray:
        h, w = src.shape
        x = np.arange(w, dtype=np.float64)[None, :].repeat(h, 0)
        good = np.isfinite(src) & (src > 0)
        target = np.where(good, x + sign * src, 0.0)
        outside = good & ((target < 0) | (target > w - 1))
        idx = np.clip(np.round(target), 0, w - 1).astype(int)
        found = np.take_along_axis(dst, idx, axis=1)
        found_ok = np.isfinite(found) & (found > 0)
        mismatch = good & found_ok & (np.abs(found - src) > tolerance_px)
        return outside | mismatch

    return one_side(disp_left, disp_right, -1.0), one_side(disp_right, disp_left, +1.0)


def _sample(name: str, left: np.ndarray, right: np.ndarray, disp: np.ndarray, occ: np.ndarray | None,
            disp_right: np.ndarray | None = None, occ_right: np.ndarray | None = None,
            valid: np.ndarray | None = None) -> StereoSample:
    disp = np.asarray(disp, np.float32)
    known = np.isfinite(disp) & (disp > 0)
    if occ is None and disp_right is not None:
        occ, derived_right = occlusion_from_disparities(disp, disp_right)
        occ_right = derived_right if occ_right is None else occ_right
    occ = np.zeros(disp.shape, bool) if occ is None else occ.astype(bool)
    if valid is None:
        valid = known | occ
    disp = np.where(known, disp, 0.0).astype(np.float32)
    return StereoSample(name, left, right, disp, valid.astype(bool), occ, disp_right, occ_right)


def _first(folder: Path, *patterns: str) -> Path | None:
    for pattern in patterns:
        hits = sorted(folder.glob(pattern))
        if hits:
            return hits[0]
    return None


def load_sceneflow_folder(folder: Path) -> StereoSample:
    disp_r = folder / "disparity_right.pfm"
    occ_l, occ_r = folder / "occlusion_left.png", folder / "occlusion_right.png"
    read_mask = lambda p: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 0 if p.exists() else None  # noqa: E731
    return _sample(folder.name, read_rgb(folder / "left.png"), read_rgb(folder / "right.png"),
                   read_pfm(folder / "disparity_left.pfm"), read_mask(occ_l),
                   read_pfm(disp_r) if disp_r.exists() else None, read_mask(occ_r))


def load_middlebury_scene(folder: Path) -> StereoSample:
    disp = read_pfm(folder / "disp0GT.pfm")
    mask_path = folder / "mask0nocc.png"
    if mask_path.exists():
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        occ = mask == 128
        valid = (mask == 255) & np.isfinite(disp) | occ
        disp = np.where(mask == 255, disp, np.inf)
        return _sample(folder.name, read_rgb(folder / "im0.png"), read_rgb(folder / "im1.png"), disp, occ, valid=valid)
    disp1 = folder / "disp1GT.pfm"
    return _sample(folder.name, read_rgb(folder / "im0.png"), read_rgb(folder / "im1.png"), disp, None,
                   read_pfm(disp1) if disp1.exists() else None)


def load_scared_keyframe(folder: Path) -> StereoSample:
    mask = cv2.imread(str(folder / "occlusion_left.png"), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise InputError(f"{folder}: no occlusion_left.png")
    left, right = read_rgb(folder / "left.png"), read_rgb(folder / "right.png")
    disp_path = _first(folder, "disparity*.tiff", "disparity*.tif", "disparity*.pfm", "disparity*.exr")
    disp = read_disparity(disp_path) if disp_path else np.zeros(mask.shape, np.float32)
    occ = mask == 128
    disp = np.where(mask == 255, disp, 0.0)
    return _sample(folder.name, left, right, disp, occ, valid=(mask == 255) | occ)


class FolderStereoDataset(Dataset):
    """A list of samples read lazily from disk (see the module docstring for the layouts)."""

    def __init__(self, root: str | Path, kind: str) -> None:
        self.root = Path(root)
        if kind not in DATASETS:
            raise InputError(f"unknown dataset kind {kind!r}; choose one of {', '.join(DATASETS)}")
        if not self.root.exists():
            raise InputError(f"dataset folder {self.root} does not exist")
        self.kind = kind
        self.items = self._index()
        if not self.items:
            raise InputError(f"no {kind} samples found under {self.root}")

    def _index(self) -> list:
        r, kind = self.root, self.kind
        if kind == "sceneflow":
            if (r / "left.png").exists():
                return [("flat", r)]
            return [("tree", p) for p in sorted(r.glob("frames_*pass/**/left/*.png"))]
        if kind == "middlebury":
            return [p.parent for p in sorted(r.glob("**/im0.png"))]
        if kind == "kitti":
            base = r / "training" if (r / "training").exists() else r
            return [(p, base) for p in sorted((base / "image_2").glob("*_10.png"))]
        if kind == "scared":
            return [p.parent for p in sorted(r.glob("**/occlusion_left.png"))]
        lefts = sorted((r / "left").glob("*"))
        return [p for p in lefts if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff")]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> StereoSample:
        item = self.items[index]
        if self.kind == "sceneflow":
            mode, path = item
            if mode == "flat":
                return load_sceneflow_folder(path)
            rel = path.relative_to(self.root)
            parts = rel.parts
            disp = self.root.joinpath("disparity", *parts[1:]).with_suffix(".pfm")
            right = self.root.joinpath(*parts[:-2], "right", parts[-1])
            disp_r = self.root.joinpath("disparity", *parts[1:-2], "right", parts[-1]).with_suffix(".pfm")
            return _sample(str(rel), read_rgb(path), read_rgb(right), read_pfm(disp), None,
                           read_pfm(disp_r) if disp_r.exists() else None)
        if self.kind == "middlebury":
            return load_middlebury_scene(item)
        if self.kind == "kitti":
            path, base = item
            disp = read_disparity(base / "disp_occ_0" / path.name)
            return _sample(path.stem, read_rgb(path), read_rgb(base / "image_3" / path.name), disp, None)
        if self.kind == "scared":
            return load_scared_keyframe(item)
        stem = item.stem
        find = lambda sub: _first(self.root / sub, f"{stem}.*")  # noqa: E731
        disp_path = find("disparity")
        if disp_path is None:
            raise InputError(f"{item}: no disparity/{stem}.* beside it")
        occ_path, disp_r_path = find("occlusion"), find("disparity_right")
        occ = cv2.imread(str(occ_path), cv2.IMREAD_GRAYSCALE) > 0 if occ_path else None
        return _sample(stem, read_rgb(item), read_rgb(self.root / "right" / item.name), read_disparity(disp_path), occ,
                       read_disparity(disp_r_path) if disp_r_path else None)


# -- training items ---------------------------------------------------------------------
class FromStep(Sampler):
    """Indices start, start + 1, ... so a resumed run sees the data it has not seen."""

    def __init__(self, start: int, length: int) -> None:
        self.start, self.length = start, length

    def __iter__(self):
        return iter(range(self.start, self.length))

    def __len__(self) -> int:
        return self.length - self.start


class Cropped(Dataset):
    """Random crops of another dataset's items (dicts or StereoSample), deterministic per index."""

    def __init__(self, base, crop: tuple[int, int], seed: int, length: int | None = None,
                 period: int | None = None) -> None:
        self.base, self.crop, self.seed, self.period = base, crop, seed, period
        self.length = length or len(base)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        item = self.base[index % len(self.base)]
        if not isinstance(item, dict):
            item = {"left": item.left, "right": item.right, "disp": item.disp, "occ_mask": item.occ_mask,
                    "occ_mask_right": item.occ_mask_right if item.occ_mask_right is not None
                    else np.zeros_like(item.occ_mask)}
        item = {k: item[k] for k in ("left", "right", "disp", "occ_mask", "occ_mask_right")}
        crop_index = index % self.period if self.period else index
        item = random_crop(item, self.crop, np.random.default_rng([self.seed, crop_index, 7]))
        disp = item["disp"].astype(np.float32).copy()
        # Occluded pixels carry no disparity supervision (they supervise the dustbin instead).
        disp[item["occ_mask"]] = 0.0
        item["disp"] = disp
        return item


class Interleaved(Dataset):
    """Item i is ``rare[i // every]`` when ``i % every == every - 1``, else ``common[i]``."""

    def __init__(self, common: Dataset, rare: Dataset, every: int) -> None:
        self.common, self.rare, self.every = common, rare, every

    def __len__(self) -> int:
        return len(self.common)

    def __getitem__(self, index: int):
        if index % self.every == self.every - 1:
            return self.rare[(index // self.every) % len(self.rare)]
        return self.common[index]


#: In ``data="mixed"``, one item in this many is a laparoscopy scene, the others flying shapes.
MIXED_LAPAROSCOPY_EVERY = 4


def training_dataset(data: str, length: int, *, crop: tuple[int, int], render_size: tuple[int, int] = (320, 256),
                     seed: int = 0, distinct_samples: int | None = None) -> Dataset:
    """``length`` training items (dicts of crops) from ``data``.

    Args:
        data: "mixed" (flying shapes, every :data:`MIXED_LAPAROSCOPY_EVERY`-th item a laparoscopy
            scene), "shapes", "synthetic" (laparoscopy) or "KIND:PATH" (a :class:`FolderStereoDataset`).
        crop: (width, height) of the random crops, px; shapes are drawn at this size.
        render_size: (width, height) laparoscopy scenes are rendered at, px.
        distinct_samples: cycle over this many samples, crops included (None: fresh data every item).
    """
    n = distinct_samples or length
    if data in ("synthetic", "shapes", "mixed"):
        # Shapes cost nothing to render, so they are drawn at the crop size (a crop would waste them).
        shapes = lambda: ShapesStereoDataset(size=crop, seed=seed, length=n)  # noqa: E731
        laparoscopy = lambda m: SyntheticStereoDataset(size=render_size, seed=seed, length=m)  # noqa: E731
        if data == "synthetic":
            base = laparoscopy(n)
        elif data == "shapes":
            base = shapes()
        else:
            base = Interleaved(shapes(), laparoscopy(n // MIXED_LAPAROSCOPY_EVERY + 1), MIXED_LAPAROSCOPY_EVERY)
    elif ":" in data:
        kind, _, path = data.partition(":")
        base = FolderStereoDataset(path, kind)
    else:
        raise InputError(f"unknown training data {data!r}: use mixed, shapes, synthetic or KIND:PATH")
    # With a fixed set of samples the crops repeat too (index modulo the set).
    return Cropped(base, crop, seed, length, distinct_samples)
