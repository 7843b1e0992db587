"""From a matcher's output to metric depth: filtering, disparity -> depth, back-projection and
resampling to the raw (unrectified) left image.

Depth is the distance along the optical axis (z), in mm, of the rectified left camera unless a
name says ``raw``. Dropped pixels are NaN.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass

import cv2
import numpy as np

from endostereo.calibration.model import StereoCalibration
from endostereo.calibration.rectify import Rectification
from endostereo.matching import MatchResult
from endostereo.errors import InputError
from endostereo.options import flag_of, option, require

#: A fixed working range of a laparoscope, mm, for callers without a calibration at hand; runs
#: take theirs from the rig (:func:`plausible_depth_range_mm`).
DEFAULT_DEPTH_RANGE_MM: tuple[float, float] = (20.0, 250.0)
#: Beyond this no endoscope sees tissue (the far wall of an insufflated abdomen), mm.
FARTHEST_TISSUE_MM = 250.0


#: Speckles: connected regions of at most this many kept pixels, per megapixel of the image, are
#: dropped (an SGBM pipeline's speckle window); scaled with the image so a setting means the same
#: at 640x512 as at 1280x1024. Chosen on the shared samples (docs/benchmarks.md, "Speckles").
DEFAULT_SPECKLE_PX_PER_MPX = 400
#: Neighbouring pixels belong to one region when their disparities differ by at most this, px.
DEFAULT_SPECKLE_RANGE_PX = 1.0


def remove_speckles(disparity_px: np.ndarray, keep: np.ndarray, max_area_px: int,
                    range_px: float = DEFAULT_SPECKLE_RANGE_PX) -> np.ndarray:
    """``keep`` without its speckles: connected regions of at most ``max_area_px`` kept pixels,
    where 4-neighbours are connected when their disparities differ by at most ``range_px``.

    A small island whose disparity disagrees with everything around it is a wrong match more often
    than a real object; OpenCV's ``filterSpeckles`` (what SGBM pipelines run) finds the islands.

    Args:
        disparity_px: H x W float disparity, px (values of dropped pixels are ignored).
        keep: H x W bool, pixels kept so far.
        max_area_px: largest region removed, px (0: nothing is removed).
        range_px: disparity step within one region, px (resolved to 1/16 px).
    Returns:
        H x W bool, a subset of ``keep``.
    """
    if disparity_px.shape != keep.shape:
        raise ValueError(f"disparity {disparity_px.shape} and keep mask {keep.shape} differ in shape")
    if max_area_px <= 0 or not keep.any():
        return keep.copy()
    dropped = np.int16(-1)
    with np.errstate(invalid="ignore"):
        # 1/16 px fixed point, as OpenCV's matchers write disparity; int16 holds up to 2047 px.
        fixed = np.where(keep & np.isfinite(disparity_px), np.clip(np.rint(disparity_px * 16.0), 0, 32767), dropped)
    fixed, _ = cv2.filterSpeckles(fixed.astype(np.int16), int(dropped), int(max_area_px),
                                  max(1, int(round(range_px * 16.0))))
    return keep & (fixed != dropped)


def speckle_area_px(image_size: tuple[int, int], px_per_mpx: float = DEFAULT_SPECKLE_PX_PER_MPX) -> int:
    """The largest speckle removed in an image of ``image_size`` (width, height) px."""
    return int(round(px_per_mpx * image_size[0] * image_size[1] / 1e6))


@dataclass(frozen=True)
class DepthFilter:
    """Which matched pixels to keep.

    Attributes:
        occlusion_threshold: drop pixels whose occlusion probability exceeds this.
        min_confidence: drop pixels whose confidence is below this. The default 0 keeps every
            pixel with a value, the consensus's untrusted ones (confidence 0) too; ``reconstruct``
            passes the matcher's threshold (:meth:`FilterSettings.confidence_threshold`).
        depth_range_mm: (near, far); drop depths outside, mm.
        speckle_px_per_mpx: drop connected regions of at most this many pixels per megapixel of
            the image that survive the filters above (:func:`remove_speckles`); 0 keeps them.
        speckle_range_px: disparity step within one region, px.
    """

    occlusion_threshold: float = 0.5
    min_confidence: float = 0.0
    depth_range_mm: tuple[float, float] = DEFAULT_DEPTH_RANGE_MM
    speckle_px_per_mpx: float = DEFAULT_SPECKLE_PX_PER_MPX
    speckle_range_px: float = DEFAULT_SPECKLE_RANGE_PX

    def __post_init__(self) -> None:
        near, far = self.depth_range_mm
        if not 0 < near < far:
            raise ValueError(f"depth range must satisfy 0 < near < far, got {near}..{far} mm")
        if not 0.0 <= self.occlusion_threshold <= 1.0:
            raise ValueError(f"occlusion threshold must lie in [0, 1], got {self.occlusion_threshold}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError(f"min confidence must lie in [0, 1], got {self.min_confidence}")
        if self.speckle_px_per_mpx < 0:
            raise ValueError(f"speckle size must be >= 0 px per megapixel, got {self.speckle_px_per_mpx}")
        if self.speckle_range_px <= 0:
            raise ValueError(f"speckle range must be positive, got {self.speckle_range_px} px")

    def apply(self, match: MatchResult, rect: Rectification, valid: np.ndarray | None = None,
              exclude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Filter ``match`` and convert it to depth.

        Args:
            match: the matcher's output for the rectified left view (H x W maps).
            rect: the rectification (focal length, baseline, principal points).
            valid: optional H x W bool, rectified pixels that see the raw image (see
                :meth:`Rectification.valid_left`); pixels outside are dropped.
            exclude: optional H x W bool, pixels to drop whatever they matched (instruments);
                dropped before the speckle test, so tissue islands they cut off go too.
        Returns:
            (keep, depth_mm): H x W bool and H x W float32 depth in mm, NaN where not kept.
        """
        depth = rect.depth_from_disparity(match.disparity_px)
        near, far = self.depth_range_mm
        with np.errstate(invalid="ignore"):
            keep = (
                np.isfinite(depth)
                & (depth >= near) & (depth <= far)
                & ~(match.occlusion_prob > self.occlusion_threshold)
                & (match.confidence >= self.min_confidence)
            )
        if valid is not None:
            keep &= valid
        if exclude is not None:
            keep &= ~exclude
        h, w = keep.shape
        keep = remove_speckles(match.disparity_px, keep, speckle_area_px((w, h), self.speckle_px_per_mpx),
                               self.speckle_range_px)
        return keep, np.where(keep, depth, np.float32(np.nan)).astype(np.float32)


#: The confidence below which a matcher's pixels are dropped unless --min-confidence says otherwise.
#: STTR's (its matching mass) at 0.2 drops wrong matches that survive the occlusion and speckle
#: tests at almost no cost in completeness; SGBM's (a ZNCC) at any threshold drops more right
#: pixels than wrong ones (docs/reconstruct.md, "Decisions"). The consensus's confidence is STTR's,
#: so it shares STTR's threshold; its untrusted pixels have confidence 0, which any positive
#: threshold drops.
DEFAULT_MIN_CONFIDENCE = {"sttr+sgbm": 0.2, "sttr": 0.2, "sgbm": 0.0}


def _mm(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of mm, got {text!r}") from None


@dataclass(frozen=True)
class FilterSettings:
    """Which matched pixels a run keeps (flags of the "filtering and depth" group); see
    :class:`DepthFilter` for what each does."""

    occlusion_threshold: float = option(0.5, "--occlusion-threshold", type=float, metavar="P",
                                        help="drop pixels whose occlusion probability exceeds P")
    min_confidence: float | None = option(
        None, "--min-confidence", type=float, metavar="C", show_default=False,
        help="drop pixels whose confidence is below C (default 0.2 for STTR and sttr+sgbm, 0 for SGBM; sttr+sgbm "
             "at 0 keeps the pixels it does not trust too)")
    depth_range_mm: tuple[float, float] | None = option(
        None, "--depth-range", type=_mm, metavar=("NEAR", "FAR"), nargs=2, show_default=False,
        help="keep depths within NEAR..FAR mm (default: what the rig can show, from its focal length, baseline "
             "and image width); SGBM searches within the disparities of this range")
    speckle_size: float = option(
        DEFAULT_SPECKLE_PX_PER_MPX, "--speckle-size", type=float, metavar="N",
        help="drop speckles: connected regions of at most N px per megapixel of the image whose disparity breaks "
             "off from their surroundings by more than 1 px; 0 keeps them")

    def __post_init__(self) -> None:
        if self.depth_range_mm is not None:
            given = self.depth_range_mm
            values = given.replace(",", " ").split() if isinstance(given, str) else given  # "20 250" (a manifest)
            try:
                object.__setattr__(self, "depth_range_mm", tuple(float(v) for v in values))
            except (TypeError, ValueError):
                raise InputError(f"{flag_of(self, 'depth_range_mm')} needs two numbers of mm, NEAR FAR, "
                                 f"got {given!r}") from None

    def depth_range_for(self, rect: Rectification) -> tuple[float, float]:
        """(near, far) mm in force for a recording: the one given, else :func:`plausible_depth_range_mm`."""
        return self.depth_range_mm if self.depth_range_mm is not None else plausible_depth_range_mm(rect)

    def confidence_threshold(self, matcher: str) -> float:
        """The minimum confidence in force for ``matcher``: the one given, else its default."""
        return DEFAULT_MIN_CONFIDENCE[matcher] if self.min_confidence is None else float(self.min_confidence)

    def depth_filter(self, matcher: str, rect: Rectification) -> "DepthFilter":
        """The filter these settings describe, for ``matcher``'s confidence and ``rect``'s range."""
        return DepthFilter(self.occlusion_threshold, self.confidence_threshold(matcher), self.depth_range_for(rect),
                           self.speckle_size)

    def relevant(self, matcher: str) -> dict:
        """The fields that decide results, the confidence threshold as it is in force."""
        return {"occlusion_threshold": self.occlusion_threshold, "confidence_threshold": self.confidence_threshold(matcher),
                "depth_range_mm": "rig" if self.depth_range_mm is None else list(self.depth_range_mm),
                "speckle_size": self.speckle_size}

    def validate(self) -> None:
        """Raise InputError, naming the flag, for a value no run can use."""
        flag = lambda name: flag_of(self, name)  # noqa: E731
        require(0.0 <= self.occlusion_threshold <= 1.0,
                f"{flag('occlusion_threshold')} must lie in [0, 1], got {self.occlusion_threshold}")
        require(self.min_confidence is None or 0.0 <= self.min_confidence <= 1.0,
                f"{flag('min_confidence')} must lie in [0, 1], got {self.min_confidence}")
        require(self.speckle_size >= 0, f"{flag('speckle_size')} must be >= 0 px per megapixel, got {self.speckle_size}")
        require(self.depth_range_mm is None or (len(self.depth_range_mm) == 2 and 0 < self.depth_range_mm[0] < self.depth_range_mm[1]),
                f"{flag('depth_range_mm')} needs 0 < NEAR < FAR, got {' '.join(f'{v:g}' for v in self.depth_range_mm or ())}")


def plausible_depth_range_mm(rect: Rectification) -> tuple[float, float]:
    """(near, far) depth, mm, that a pair of ``rect`` can show: near where the disparity is half
    the image width (nearer, the two views share less than half of it and no matcher finds the
    match), far at :data:`FARTHEST_TISSUE_MM`. It follows the rig: a short baseline or a close
    scope moves ``near`` in, with nothing fixed in mm."""
    near = float(rect.focal_px * rect.baseline_mm / (rect.image_size[0] / 2.0))
    return near, max(FARTHEST_TISSUE_MM, 2.0 * near)


def disparity_range_px(rect: Rectification, depth_range_mm: tuple[float, float]) -> tuple[float, float]:
    """(smallest, largest) disparity in px of points within ``depth_range_mm`` for ``rect``."""
    near, far = depth_range_mm
    small, large = rect.disparity_from_depth(np.array([far, near]))
    return float(small), float(large)


def backproject(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """3-D points of the finite pixels of a depth map, in the camera frame, mm.

    Args:
        depth_mm: H x W float depth along the optical axis, NaN where absent.
        K: 3 x 3 intrinsics, px.
    Returns:
        N x 3 float32 points (row-major pixel order).
    """
    v, u = np.nonzero(np.isfinite(depth_mm))
    z = depth_mm[v, u].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1).astype(np.float32)


class RawDepthResampler:
    """Depth of the rectified left view resampled to the raw left image (SCARED's ground-truth view).

    For every raw pixel the rectified pixel it maps to is computed once (undistortion plus the
    rectifying rotation ``R1``); depth is taken from the nearest rectified pixel, so no value is
    blended across an edge or a dropped pixel, and converted from the rectified optical axis to
    the raw one (the two cameras differ by ``R1``).
    """

    def __init__(self, calib: StereoCalibration, rect: Rectification) -> None:
        w, h = calib.image_size
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        if calib.distortion_model == "fisheye":
            rect_pts = cv2.fisheye.undistortPoints(pts, calib.K1, calib.D1[:4], R=rect.R1, P=rect.P1)
        else:
            rect_pts = cv2.undistortPoints(pts, calib.K1, calib.D1, R=rect.R1, P=rect.P1)
        rect_pts = rect_pts.reshape(h, w, 2)
        self.map_x = np.ascontiguousarray(rect_pts[..., 0], dtype=np.float32)
        self.map_y = np.ascontiguousarray(rect_pts[..., 1], dtype=np.float32)
        K = rect.K
        xn = (rect_pts[..., 0] - K[0, 2]) / K[0, 0]
        yn = (rect_pts[..., 1] - K[1, 2]) / K[1, 1]
        # z_raw = (R1^T X_rect)_z = R1[:, 2] . X_rect with X_rect = z_rect * (xn, yn, 1).
        R1 = rect.R1
        self.z_factor = (R1[0, 2] * xn + R1[1, 2] * yn + R1[2, 2]).astype(np.float32)

    def __call__(self, depth_rect_mm: np.ndarray) -> np.ndarray:
        """H x W float32 depth along the raw left optical axis, mm, NaN where unknown."""
        sampled = cv2.remap(depth_rect_mm.astype(np.float32), self.map_x, self.map_y, cv2.INTER_NEAREST,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
        return sampled * self.z_factor
