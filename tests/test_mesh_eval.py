"""The per-pixel measure of error that survives fusion (``slow_depth_error_mm``)."""
import numpy as np
import pytest

from endostereo.mesh_eval import slow_depth_error_mm, slow_window_px


def test_slow_window_scales_with_the_frame_and_stays_odd():
    assert slow_window_px(640) == 15
    assert slow_window_px(1280) == 31
    assert all(slow_window_px(w) % 2 == 1 and slow_window_px(w) >= 3 for w in (8, 50, 320, 333, 1920))


def test_a_bias_survives_and_noise_averages_away():
    rng = np.random.default_rng(0)
    truth = 60.0 + 20.0 * rng.random((64, 96))  # any surface: only the error matters
    bias = slow_depth_error_mm(truth + 0.4, truth, window_px=15)
    # All but the corners: pixel (r, c) of a corner has (8 + r)(8 + c) of its 225 window pixels
    # in the frame, at most 112 (under half) for 23 of them.
    assert bias.size == 64 * 96 - 4 * 23
    assert bias.dtype == np.float32
    np.testing.assert_allclose(bias, 0.4, atol=1e-5)
    # +-1 mm alternating from pixel to pixel: a window of 225 px sums to +-1 (or, where the
    # constant border cuts it, to at most 1 over the 113 - 224 px it holds).
    checker = np.where(np.indices(truth.shape).sum(0) % 2 == 0, 1.0, -1.0)
    noise = slow_depth_error_mm(truth + checker, truth, window_px=15)
    assert noise.max() <= 1.0 / 113 + 1e-6
    # Independent noise of 1 mm: a full window's mean has a standard deviation of 1 / 15 mm, so
    # the median of its magnitude is 0.674 / 15 = 0.045 mm (the windows overlap, so the sample
    # median scatters: 0.037 - 0.064 mm over many seeds).
    white = slow_depth_error_mm(truth + rng.normal(0.0, 1.0, truth.shape), truth, window_px=15)
    assert 0.03 < np.median(white) < 0.07


def _reference(depth: np.ndarray, truth: np.ndarray, window: int) -> list[float]:
    """The measure pixel by pixel, in plain loops (row-major order)."""
    h, w = depth.shape
    r = window // 2
    out = []
    for y in range(h):
        for x in range(w):
            if not (np.isfinite(depth[y, x]) and np.isfinite(truth[y, x])):
                continue
            d = depth[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1]
            t = truth[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1]
            errors = (d - t)[np.isfinite(d) & np.isfinite(t)]
            if errors.size >= 0.5 * window * window:
                out.append(abs(float(np.mean(errors, dtype=np.float64))))
    return out


def test_matches_a_loop_over_the_pixels_with_holes_and_borders():
    rng = np.random.default_rng(1)
    truth = 50.0 + 30.0 * rng.random((23, 31))
    depth = truth + rng.normal(0.3, 0.5, truth.shape)
    depth[rng.random(truth.shape) < 0.3] = np.nan  # holes: pixels without depth
    depth[:, 20:] = np.nan  # and a region without any
    truth[5, 7] = np.nan  # a pixel without ground truth
    values = slow_depth_error_mm(depth, truth, window_px=7)
    expected = _reference(depth, truth, 7)
    assert len(expected) > 100
    np.testing.assert_allclose(values, expected, atol=1e-5)
    assert slow_depth_error_mm(np.full(truth.shape, np.nan), truth, window_px=7).size == 0


def test_the_default_window_follows_the_width_of_a_float32_map():
    rng = np.random.default_rng(2)
    truth = (60.0 + 20.0 * rng.random((48, 320))).astype(np.float32)  # wide: width and height differ
    depth = (truth + rng.normal(0.2, 0.5, truth.shape)).astype(np.float32)
    default = slow_depth_error_mm(depth, truth)
    np.testing.assert_array_equal(default, slow_depth_error_mm(depth, truth, window_px=slow_window_px(320)))
    assert not np.array_equal(default, slow_depth_error_mm(depth, truth, window_px=slow_window_px(48)))


def test_refuses_maps_of_other_shapes_and_even_windows():
    with pytest.raises(ValueError, match="shape"):
        slow_depth_error_mm(np.zeros((4, 5)), np.zeros((5, 4)))
    for window in (4, 3.5, True):
        with pytest.raises(ValueError, match="odd"):
            slow_depth_error_mm(np.zeros((9, 9)), np.zeros((9, 9)), window_px=window)
