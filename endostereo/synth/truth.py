"""Exact stereo ground truth from the rectified views' ray hits.

Both rectified views are rendered by casting rays through the rectified cameras, so the depth
of every rectified pixel is the ray parameter of its hit (see :class:`endostereo.synth.rig.View`)
and its disparity follows exactly: ``d = f * B / Z - (cx_right - cx_left)``. A left pixel is
occluded in the right view when the segment from its surface point to the right camera's centre
crosses a surface, and outside it when its match falls off the right image.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endostereo.calibration.rectify import Rectification
from endostereo.synth.materials import INSTRUMENT_MATERIALS
from endostereo.synth.raycast import Caster
from endostereo.synth.render import ViewHits

#: Values of the occlusion PNGs.
VISIBLE, OUTSIDE, OCCLUDED = 0, 128, 255


@dataclass(frozen=True)
class StereoTruth:
    """Ground truth of a rectified pair (all H x W).

    Attributes:
        disparity_px, disparity_right_px: float32 disparity of the left / right view, px
            (left x - right x of the same point); NaN where a pixel sees nothing.
        depth_mm, depth_right_mm: float32 depth along the rectified optical axes, mm.
        occlusion, occlusion_right: uint8, :data:`VISIBLE` where the point is seen by the other
            view, :data:`OCCLUDED` where a surface hides it from the other camera,
            :data:`OUTSIDE` where its match falls outside the other image.
        instrument, instrument_right: bool, the pixel shows an instrument.
    """

    disparity_px: np.ndarray
    depth_mm: np.ndarray
    occlusion: np.ndarray
    instrument: np.ndarray
    disparity_right_px: np.ndarray
    depth_right_mm: np.ndarray
    occlusion_right: np.ndarray
    instrument_right: np.ndarray


def _occlusion(vh: ViewHits, other_centre_mm: np.ndarray, disparity_px: np.ndarray, sign: float,
               caster: Caster) -> np.ndarray:
    """Occlusion map of one view; ``sign`` -1 for the left view (match at x - d), +1 for the right."""
    h, w = disparity_px.shape
    x_other = np.arange(w, dtype=np.float32)[None, :] + sign * disparity_px
    hit = vh.hits.hit.reshape(h, w)
    # A pixel covers [x - 0.5, x + 0.5): the match is in the image while it lands on a pixel.
    inside = hit & (x_other >= -0.5) & (x_other < w - 0.5)
    out = np.full((h, w), OUTSIDE, np.uint8)
    out[inside] = VISIBLE
    idx = np.flatnonzero(inside)
    blocked = caster.blocked(vh.hits.points[idx], other_centre_mm)
    out.reshape(-1)[idx[blocked]] = OCCLUDED
    return out


def stereo_truth(rect: Rectification, left: ViewHits, right: ViewHits, caster: Caster) -> StereoTruth:
    """Ground truth from the hits of the rectified left and right views (same instant and pose)."""
    f, baseline, doffs = rect.focal_px, rect.baseline_mm, rect.doffs_px
    depth_l, depth_r = left.depth_mm, right.depth_mm
    with np.errstate(invalid="ignore"):
        disp_l = (f * baseline / depth_l.astype(np.float64) - doffs).astype(np.float32)
        disp_r = (f * baseline / depth_r.astype(np.float64) - doffs).astype(np.float32)
    h, w = depth_l.shape
    instrument = lambda vh: np.isin(vh.hits.material, INSTRUMENT_MATERIALS).reshape(h, w)  # noqa: E731
    return StereoTruth(
        disparity_px=disp_l, depth_mm=depth_l,
        occlusion=_occlusion(left, right.origin_mm, disp_l, -1.0, caster), instrument=instrument(left),
        disparity_right_px=disp_r, depth_right_mm=depth_r,
        occlusion_right=_occlusion(right, left.origin_mm, disp_r, +1.0, caster), instrument_right=instrument(right),
    )
