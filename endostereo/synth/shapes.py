"""Endless "flying shapes" stereo pairs: textured slanted planes at random depths, exact truth.

The laparoscopy scenes (:mod:`endostereo.synth.dataset`) are smooth tissue with few, soft textures
and a narrow disparity range; a matcher that must also work zero-shot on natural scenes
(Middlebury, Scene Flow) learns matching faster from what FlyingThings3D gives: many textures,
depth discontinuities everywhere, disparities from 0 to a large part of the image width. These
scenes give that at a few milliseconds per pair, with no ray casting.

A scene is a stack of layers in left-image coordinates: a background plane that fills the view and
``shapes`` random polygons and ellipses, each with its own texture and a planar disparity
``d(x, y) = a + b x + c y``. The right view of a plane is an affine warp of its left view
(``x_R = x_L - d(x_L, y)``), so both views are rendered by sampling each layer's texture, and a
per-pixel z-buffer (the largest disparity is nearest) decides what each view sees. A left pixel is
occluded when its point falls outside the right image or the right view sees something nearer
there; likewise for the right view.
"""
from __future__ import annotations

import cv2
import numpy as np
from torch.utils.data import Dataset

from endostereo.synth.photos import photo_texture

#: Disparities nearer than this to the visible surface count as the same surface, px.
SAME_SURFACE_PX = 1.0


def _noise(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Multi-octave colour value noise, H x W x 3 in about [0, 1]."""
    out = np.zeros((h, w, 3), np.float32)
    cell = float(rng.uniform(2.0, 24.0))
    amp, total = 1.0, 0.0
    while cell < max(h, w):
        gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
        grid = rng.random((gh, gw, 3), dtype=np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= float(rng.uniform(0.4, 0.9))
        cell *= 2.0
    return out / total


def _gratings(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Sums of random sine gratings in random colours, H x W x 3 in [0, 1]."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.zeros((h, w, 3), np.float32)
    for _ in range(int(rng.integers(1, 4))):
        theta, period = rng.uniform(0, np.pi), rng.uniform(3.0, 40.0)
        wave = np.sin(2 * np.pi * (x * np.cos(theta) + y * np.sin(theta)) / period + rng.uniform(0, 2 * np.pi))
        out += wave[..., None] * rng.uniform(-1, 1, 3).astype(np.float32)
    return (out - out.min()) / max(float(np.ptp(out)), 1e-6)


def _blobs(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Random discs, rectangles and lines on a random colour, H x W x 3 in [0, 1]."""
    img = np.full((h, w, 3), rng.random(3), np.float32)
    for _ in range(int(rng.integers(20, 120))):
        colour = tuple(float(v) for v in rng.random(3))
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        size = int(rng.integers(2, max(3, min(h, w) // 6)))
        kind = rng.integers(3)
        if kind == 0:
            cv2.circle(img, (cx, cy), size, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (cx, cy), (cx + size, cy + int(rng.integers(2, size + 3))), colour, -1)
        else:
            end = (cx + int(rng.integers(-3 * size, 3 * size)), cy + int(rng.integers(-3 * size, 3 * size)))
            cv2.line(img, (cx, cy), end, colour, int(rng.integers(1, 4)), cv2.LINE_AA)
    return img


def _dead_leaves(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A dead-leaves image, H x W x 3 in [0, 1]: opaque discs, ellipses and squares of random
    colours stacked until the view is covered about three times, radii drawn from p(r) ~ r^-3
    (the law that gives natural images their scale invariance), then a slight random defocus."""
    img = np.empty((h, w, 3), np.float32)
    img[:] = rng.random(3)
    r_min, r_max = float(rng.uniform(1.5, 4.0)), max(h, w) / 4.0
    mean_area = np.pi * 2.0 * r_min**2 * np.log(r_max / r_min)
    u = rng.random(int(3 * h * w / mean_area))
    for r in (r_min**-2 - u * (r_min**-2 - r_max**-2)) ** -0.5:  # inverse CDF of p(r) ~ r^-3
        colour = tuple(float(v) for v in rng.random(3))
        cx, cy, size = int(rng.integers(0, w)), int(rng.integers(0, h)), max(1, int(r))
        kind = rng.integers(3)
        if kind == 0:
            cv2.circle(img, (cx, cy), size, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            axes = (size, max(1, int(r * rng.uniform(0.2, 1.0))))
            cv2.ellipse(img, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
        else:
            cv2.rectangle(img, (cx - size, cy - size), (cx + size, cy + int(size * rng.uniform(0.2, 1.5))), colour, -1)
    sigma = float(rng.uniform(0.0, 1.2))
    return cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0.3 else img


#: Share of textures that are natural photographs (:mod:`endostereo.synth.photos`): the structure
#: of real scenes, which the procedural textures lack.
PHOTO_SHARE = 0.35
#: Share of textures that are dead leaves. Their sharp colour edges inside one surface teach the
#: context adjustment layer that an image edge is not a depth edge; without them it copied real
#: scenes' texture into the disparity (docs/model-card.md, "The context adjustment layer").
DEAD_LEAVES_SHARE = 0.3
#: Share of textures that are plain: one colour under the shading ramp with faint noise. Large
#: untextured surfaces (FlyingThings3D's grey boxes, walls, instrument shafts) are where matching
#: must come from the outline and the context; the procedural textures never had any.
PLAIN_SHARE = 0.1


def random_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random texture, H x W x 3 float32: photographs (:data:`PHOTO_SHARE`) and dead leaves
    (:data:`DEAD_LEAVES_SHARE`) at a random contrast (in [0, 1]); plain colours
    (:data:`PLAIN_SHARE`) and noise, gratings or blobs mixed with noise under a smooth shading ramp
    (in [0, 1.75]: the 8-bit conversion clips, so some surfaces saturate, as real ones do)."""
    u = rng.random()
    if u < PHOTO_SHARE + DEAD_LEAVES_SHARE:
        lo, hi = sorted(rng.uniform(0.0, 1.0, 2))
        hi = max(hi, lo + 0.5)
        tex = photo_texture(rng, h, w) if u < PHOTO_SHARE else _dead_leaves(rng, h, w)
        return np.clip(lo + (hi - lo) * tex, 0.0, 1.0)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    ramp = 1.0 + rng.uniform(-0.4, 0.4) * (x / w - 0.5) + rng.uniform(-0.4, 0.4) * (y / h - 0.5)
    if u < PHOTO_SHARE + DEAD_LEAVES_SHARE + PLAIN_SHARE:
        colour = rng.uniform(0.1, 0.9, 3).astype(np.float32)
        faint = float(rng.uniform(0.0, 0.03)) * (_noise(rng, h, w) - 0.5)
        return (colour + faint) * ramp[..., None]
    kind = rng.integers(3)
    tex = (_noise, _gratings, _blobs)[kind](rng, h, w)
    if kind != 0:
        mix = float(rng.uniform(0.0, 0.5))
        tex = (1 - mix) * tex + mix * _noise(rng, h, w)
    lo, hi = sorted(rng.uniform(0.0, 1.0, 2))
    hi = max(hi, lo + 0.25)
    return (lo + (hi - lo) * tex) * ramp[..., None]


def _shape_mask(rng: np.random.Generator, h: int, w: int, view_w: int, view_h: int) -> np.ndarray:
    """A filled random polygon or ellipse somewhere over the view, H x W float32 in {0, 1}."""
    mask = np.zeros((h, w), np.uint8)
    cx, cy = rng.uniform(0, view_w), rng.uniform(0, view_h)
    radius = rng.uniform(0.04, 0.3) * max(view_w, view_h)
    if rng.random() < 0.35:
        axes = (int(radius), int(radius * rng.uniform(0.3, 1.0)))
        cv2.ellipse(mask, (int(cx), int(cy)), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    else:
        n = int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        radii = radius * rng.uniform(0.4, 1.0, n)
        pts = np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], axis=1)
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1)
    return mask.astype(np.float32)


def render_shapes_pair(rng: np.random.Generator, size: tuple[int, int], max_disparity_px: float,
                       shapes: int) -> dict[str, np.ndarray]:
    """One scene of ``shapes`` textured planes over a background plane, rendered in both views.

    Args:
        size: (width, height) px.
        max_disparity_px: the largest disparity in the scene, px.
        shapes: foreground shapes.

    Returns:
        ``left``, ``right`` (H x W x 3 uint8), ``disp``, ``disp_right`` (H x W float32, px),
        ``occ_mask``, ``occ_mask_right`` (H x W bool).
    """
    w, h = size
    # Layers are drawn in left coordinates on a canvas wide enough for what the right view sees.
    cw = w + int(np.ceil(max_disparity_px)) + 2
    y, x = np.mgrid[0:h, 0:cw].astype(np.float32)
    bg_hi = max_disparity_px * float(rng.uniform(0.0, 0.5))
    layers = [(np.ones((h, cw), np.float32), _plane(rng, w, h, 0.0, bg_hi))]
    for _ in range(shapes):
        near = float(rng.uniform(bg_hi, max_disparity_px))
        layers.append((_shape_mask(rng, h, cw, w, h), _plane(rng, w, h, max(0.0, near - 0.2 * max_disparity_px), near)))

    def view(coords_x: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(image H x W x 3, disparity H x W) of one view; coords_x maps its pixels to each layer."""
        best_d = np.full((h, w), -np.inf, np.float32)
        image = np.zeros((h, w, 3), np.float32)
        for (mask, (a, b, c)), texture in zip(layers, textures):
            if coords_x is None:  # left view: the canvas itself
                xl = x[:, :w]
                m, t = mask[:, :w] > 0.5, texture[:, :w]
            else:  # right view: x_L = (x_R + a + c y) / (1 - b)
                xl = (coords_x + a + c * y[:, :w]) / (1.0 - b)
                m = cv2.remap(mask, xl, y[:, :w], cv2.INTER_LINEAR, borderValue=0) > 0.5
                t = cv2.remap(texture, xl, y[:, :w], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            d = a + b * xl + c * y[:, :w]
            nearer = m & (d > best_d)
            best_d[nearer] = d[nearer]
            image[nearer] = t[nearer]
        return image, best_d

    textures = [random_texture(rng, h, cw) for _ in layers]
    left, disp = view(None)
    right, disp_right = view(x[:, :w])
    rows = np.arange(h)[:, None]
    # Left pixel -> right image at x - d: occluded outside it or behind something nearer there.
    xr = np.round(x[:, :w] - disp).astype(np.int64)
    inside = xr >= 0
    seen = disp_right[rows, np.clip(xr, 0, w - 1)]
    occ = ~inside | (seen > disp + SAME_SURFACE_PX)
    xl = np.round(x[:, :w] + disp_right).astype(np.int64)
    inside_r = xl < w
    seen_r = disp[rows, np.clip(xl, 0, w - 1)]
    occ_right = ~inside_r | (seen_r > disp_right + SAME_SURFACE_PX)
    to_u8 = lambda im: np.clip(im * 255.0 + 0.5, 0, 255).astype(np.uint8)  # noqa: E731
    return {"left": to_u8(left), "right": to_u8(right), "disp": disp, "disp_right": disp_right,
            "occ_mask": occ, "occ_mask_right": occ_right}


def _plane(rng: np.random.Generator, w: int, h: int, lo: float, hi: float) -> tuple[float, float, float]:
    """(a, b, c) of a plane d = a + b x + c y whose disparity over the view stays in [lo, hi]."""
    span = (hi - lo) * float(rng.uniform(0.0, 1.0))
    slope_x, slope_y = rng.uniform(-1, 1, 2) * span
    b = float(np.clip(slope_x / w, -0.2, 0.2))
    c = float(slope_y / h)
    corners = [b * px + c * py for px in (0, w) for py in (0, h)]
    a = float(rng.uniform(lo - min(corners), max(lo - min(corners), hi - max(corners))))
    return a, b, c


class ShapesStereoDataset(Dataset):
    """Map-style dataset of flying-shapes stereo pairs, drawn from (seed, index) alone.

    Args:
        size: (width, height) px of the images.
        seed: dataset seed.
        length: number of items.
        max_disparity_frac: range of each scene's largest disparity, as fractions of the width.
        shapes: range of the number of foreground shapes.

    Items are dicts of numpy arrays with the keys of :func:`render_shapes_pair`.
    """

    def __init__(self, size: tuple[int, int] = (320, 256), seed: int = 0, length: int = 10000,
                 max_disparity_frac: tuple[float, float] = (0.05, 0.4), shapes: tuple[int, int] = (3, 14)) -> None:
        self.size = (int(size[0]), int(size[1]))
        self.seed, self.length = int(seed), int(length)
        self.max_disparity_frac, self.shapes = max_disparity_frac, shapes

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for a dataset of {self.length}")
        rng = np.random.default_rng([self.seed, int(index), 31])
        max_disp = float(rng.uniform(*self.max_disparity_frac)) * self.size[0]
        shapes = int(rng.integers(self.shapes[0], self.shapes[1] + 1))
        return render_shapes_pair(rng, self.size, max_disp, shapes)
