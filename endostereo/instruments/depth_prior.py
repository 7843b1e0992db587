"""How much nearer than the tissue around it each pixel is: the measure the depth priors decide by.

Instruments are the nearest surfaces in a laparoscopic view: they enter between the scope and the
tissue. A pixel's disparity minus the disparity of the tissue around it (its *relative disparity*)
is therefore clearly positive on an instrument and about zero on tissue. The tissue level is taken
robustly, without knowing where the instruments are: the disparity map is cut into square cells
(:data:`CELLS_ACROSS` across the frame), each cell's median is taken, and the tissue level of a
cell is a low percentile of the cell medians within a window around it. Instruments are nearer,
so their cells sit in the upper part of that distribution and a low percentile keeps to the tissue
even where instruments cover most of the window.

Only disparity differences enter, so a pair rectified without zero-disparity principal points (whose
disparities are offset by a constant, even negative on far tissue) gives the same result. Pixels
without a disparity (NaN: occluded, textureless, specular) take their cell's median; a cell
without any stays NaN, and the priors treat such pixels as unknown.

Units: disparities in pixels of the frame they belong to (x_left - x_right).
"""
from __future__ import annotations

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

#: Cells across the frame's width: 32 px cells at 1280 px, 16 px at 640 px, so the measure is the
#: same at any resolution; large enough that a cell median survives the holes SGBM leaves on
#: instruments, small enough that a shaft spans several cells.
CELLS_ACROSS = 40


def _nan_percentile(values: np.ndarray, percentile: float) -> np.ndarray:
    """``percentile`` (0-100, linear interpolation as :func:`numpy.percentile`) of the finite values
    along the last axis, NaN where there are none. :func:`numpy.nanpercentile` does the same one
    row at a time when NaNs are present, which is many times slower on these small rows."""
    ordered = np.sort(values, axis=-1)  # NaN sorts last
    count = np.isfinite(ordered).sum(axis=-1)
    position = percentile / 100.0 * np.maximum(count - 1, 0)
    low = np.floor(position).astype(np.intp)
    high = np.minimum(low + 1, np.maximum(count - 1, 0))
    below = np.take_along_axis(ordered, low[..., None], axis=-1)[..., 0]
    above = np.take_along_axis(ordered, high[..., None], axis=-1)[..., 0]
    result = below + (position - low) * (above - below)
    return np.where(count > 0, result, np.nan)


def _cell_medians(disparity_px: np.ndarray, cell_px: int) -> np.ndarray:
    """gh x gw median of the finite values of each ``cell_px`` square (NaN where a cell has none);
    the frame's last partial row and column of cells are left out."""
    h, w = disparity_px.shape
    gh, gw = max(1, h // cell_px), max(1, w // cell_px)
    cells = disparity_px[:gh * cell_px, :gw * cell_px].reshape(gh, cell_px, gw, cell_px)
    return _nan_percentile(cells.transpose(0, 2, 1, 3).reshape(gh, gw, -1), 50.0)


def _tissue_level(cells: np.ndarray, window_cells: int, percentile: float) -> np.ndarray:
    """gh x gw: the ``percentile`` of the finite cell medians within ``window_cells`` of each cell
    (a square of 2 * window_cells + 1 cells); the frame's median where a window has none."""
    pad = np.pad(cells, window_cells, mode="constant", constant_values=np.nan)
    windows = sliding_window_view(pad, (2 * window_cells + 1,) * 2).reshape(*cells.shape, -1)
    level = _nan_percentile(windows, percentile)
    fallback = _nan_percentile(cells.ravel(), 50.0)
    return np.where(np.isfinite(level), level, fallback)


def relative_disparity(disparity_px: np.ndarray, window_width: float, percentile: float) -> np.ndarray:
    """H x W float32: how much nearer than the tissue around it each pixel is, px of disparity.

    Args:
        disparity_px: H x W disparity of the left frame, px (NaN where there is none).
        window_width: width of the square window the tissue level is taken over, as a fraction of
            the frame's width (0.25: a quarter of it).
        percentile: the percentile (0-100) of the cell medians in that window taken as the tissue.
    Returns:
        disparity (or, where it is NaN, its cell's median) minus the tissue level; NaN where
        neither the pixel nor its cell has a disparity. All NaN when the map has no disparity at all.
    """
    d = np.asarray(disparity_px, dtype=np.float32)
    h, w = d.shape
    cell_px = max(1, min(w // CELLS_ACROSS, h))  # never taller than the frame
    cells = _cell_medians(d, cell_px)
    window_cells = max(1, int(round(window_width * cells.shape[1] / 2)))
    level = _tissue_level(cells, window_cells, percentile).astype(np.float32)
    # Cell values cover the whole frame: the last partial cells take their neighbours' (replicate).
    gh, gw = cells.shape
    pad = ((0, h - gh * cell_px), (0, w - gw * cell_px))
    level_px = np.pad(cv2.resize(level, (gw * cell_px, gh * cell_px), interpolation=cv2.INTER_LINEAR), pad,
                      mode="edge")
    cell_values = np.pad(np.repeat(np.repeat(cells.astype(np.float32), cell_px, 0), cell_px, 1), pad, mode="edge")
    return np.where(np.isfinite(d), d, cell_values) - level_px
