"""The instrument segmenter's training augmentation: where and how large a frame is seen, and how
its colours, exposure, blur, compression and surgical clutter (glints, blood, smoke, pale tissue)
vary, so the network keys on shape and reflectance rather than on one renderer's look.

Images are H x W x 3 uint8 RGB, masks H x W bool (instrument); every function draws its randomness
from the ``rng`` it is given, so a seed fixes a batch.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch

if TYPE_CHECKING:
    from endostereo.train.instruments import FrameSet


# -- augmentation ---------------------------------------------------------------------------------
def _geometric(rng: np.random.Generator, image: np.ndarray, label: np.ndarray,
               size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Random scale (0.7-2.5: up to the close-ups of a shaft passing near the scope), crop or pad
    back to ``size``, flips. ``label`` is an H x W uint8 label map (0 tissue, 1 instrument, 2 not
    labelled), resized nearest, so labels never blend."""
    w, h = size
    scale = float(np.exp(rng.uniform(np.log(0.7), np.log(2.5))))
    sw, sh = max(8, int(round(image.shape[1] * scale))), max(8, int(round(image.shape[0] * scale)))
    image = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    label = cv2.resize(label.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST)
    if sw < w or sh < h:  # pad with the image's own border, as a wider view would continue it
        image = cv2.copyMakeBorder(image, 0, max(0, h - sh), 0, max(0, w - sw), cv2.BORDER_REFLECT)
        label = cv2.copyMakeBorder(label, 0, max(0, h - sh), 0, max(0, w - sw), cv2.BORDER_REFLECT)
    y0 = int(rng.integers(0, image.shape[0] - h + 1))
    x0 = int(rng.integers(0, image.shape[1] - w + 1))
    image, label = image[y0:y0 + h, x0:x0 + w], label[y0:y0 + h, x0:x0 + w]
    if rng.random() < 0.5:
        image, label = image[:, ::-1], label[:, ::-1]
    if rng.random() < 0.3:
        image, label = image[::-1], label[::-1]
    return np.ascontiguousarray(image), np.ascontiguousarray(label)


def _blobs(rng: np.random.Generator, h: int, w: int, count: int, sigma_px: tuple[float, float]) -> np.ndarray:
    """H x W float32 sum of ``count`` random elongated Gaussian blobs, peak 1 each."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.zeros((h, w), np.float32)
    for _ in range(count):
        cx, cy, angle = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0, np.pi)
        su, sv = rng.uniform(*sigma_px), rng.uniform(*sigma_px) * rng.uniform(0.2, 1.0)
        u = np.cos(angle) * (xx - cx) + np.sin(angle) * (yy - cy)
        v = -np.sin(angle) * (xx - cx) + np.cos(angle) * (yy - cy)
        out += np.exp(-0.5 * ((u / su) ** 2 + (v / sv) ** 2))
    return out


#: Linear RGB tints of pale tissue the renderer lacks: white ligament and fascia, bluish and
#: purple veins seen through thin peritoneum.
_PALE_TINTS = np.array([[0.85, 0.84, 0.80], [0.55, 0.58, 0.72], [0.62, 0.50, 0.68]], np.float32)


def _surgical(rng: np.random.Generator, x: np.ndarray, strength: float, mask: np.ndarray | None = None) -> np.ndarray:
    """What real surgical frames add to a render (H x W x 3 float in [0, 1]), each at random with
    probability ``strength`` x its own: pale, unsaturated tissue patches (white fascia, bluish veins;
    on the tissue only, where ``mask``, H x W bool instrument, is False), small saturating specular
    blobs anywhere (so a highlight alone does not make metal), dark red stains (blood on tissue and
    tools alike: the mask stays), a red cast, and linear motion blur."""
    h, w = x.shape[:2]
    if mask is not None and rng.random() < 0.5 * strength:
        # Unsaturated tissue keeps its shading and texture (the luminance), so only shape and
        # context tell it from a shaft.
        alpha = np.minimum(_blobs(rng, h, w, int(rng.integers(1, 4)), (10.0, 60.0)), 1.0) * rng.uniform(0.6, 1.0)
        alpha = (alpha * ~mask)[..., None]
        tint = _PALE_TINTS[int(rng.integers(len(_PALE_TINTS)))]
        pale = x.mean(axis=2, keepdims=True) * tint / tint.mean() * rng.uniform(0.9, 1.5)
        x = x * (1 - alpha) + pale * alpha
    if rng.random() < 0.5 * strength:
        glint = _blobs(rng, h, w, int(rng.integers(1, 12)), (0.8, 5.0))
        x = x + rng.uniform(0.6, 2.0) * np.minimum(glint, 1.0)[..., None]
    if rng.random() < 0.35 * strength:
        stain = np.minimum(_blobs(rng, h, w, int(rng.integers(1, 5)), (3.0, 25.0)), 1.0)[..., None]
        blood = np.array([0.35, 0.03, 0.03], np.float32) * rng.uniform(0.4, 1.2)
        x = x * (1 - 0.9 * stain) + blood * 0.9 * stain
    if rng.random() < 0.3 * strength:
        x = x * np.array([rng.uniform(1.0, 1.3), rng.uniform(0.7, 0.95), rng.uniform(0.65, 0.95)], np.float32)
    if rng.random() < 0.25 * strength:
        length = int(rng.integers(3, 16))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2] = 1.0 / length
        turn = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, turn, (length, length))
        x = cv2.filter2D(x, -1, kernel / max(float(kernel.sum()), 1e-6))
    return x


def _photometric(rng: np.random.Generator, image: np.ndarray, surgical: float = 0.0,
                 mask: np.ndarray | None = None) -> np.ndarray:
    """Exposure, contrast, white balance, saturation, hue, gamma, blur, noise and JPEG, all random;
    with ``surgical`` > 0 also darker exposures, desaturation and :func:`_surgical`'s changes
    (``mask``: H x W bool instrument pixels, which pale tissue patches leave alone)."""
    x = image.astype(np.float32) / 255.0
    low = 0.5 if rng.random() >= 0.3 * surgical else 0.3
    x = x * rng.uniform(low, 1.6) * rng.uniform(0.8, 1.25, 3).astype(np.float32)
    if surgical > 0:
        x = _surgical(rng, x, surgical, mask)
    grey = x.mean(axis=2, keepdims=True)
    x = grey + rng.uniform(0.5 if rng.random() >= 0.25 * surgical else 0.2, 1.5) * (x - grey)  # saturation
    angle = np.deg2rad(rng.uniform(-25, 25))  # hue: rotate the chroma plane (YIQ)
    yiq = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], np.float32)
    rot = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]], np.float32)
    x = x @ (np.linalg.inv(yiq) @ rot @ yiq).T.astype(np.float32)
    mean = x.mean()
    x = mean + rng.uniform(0.7, 1.3) * (x - mean)  # contrast
    x = np.clip(x, 0.0, 1.0) ** rng.uniform(0.6, 1.6)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.5, 2.0)))
    x = x + rng.normal(0.0, rng.uniform(0.0, 0.04), x.shape).astype(np.float32)
    out = np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
    if rng.random() < 0.5:
        ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 96))])
        out = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if ok else out
    return out


def augmented_batch(frames: FrameSet, indices: np.ndarray, rng: np.random.Generator,
                    size: tuple[int, int], surgical: float = 0.0,
                    real: FrameSet | None = None, real_share: float = 0.0,
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N x 3 x H x W float images in [0, 1], N x 1 x H x W float masks, N x 1 x H x W float
    weights: 0 where a frame's label says nothing, its ``ignore`` regions) of the frames at
    ``indices`` (``surgical``: see :func:`_photometric`). With ``real`` (labelled real frames) each
    sample is, with probability ``real_share``, one of them drawn at random instead; they get the
    same augmentation, as a real frame of another rig differs from these as much as a render does."""
    images, masks, weights = [], [], []
    for i in indices:
        source = frames
        if real is not None and rng.random() < real_share:
            source, i = real, int(rng.integers(0, len(real.images)))
        label = source.masks[i].astype(np.uint8)
        if source.ignore is not None:
            label[source.ignore[i]] = 2
        image, label = _geometric(rng, source.images[i], label, size)
        mask = label == 1
        images.append(_photometric(rng, image, surgical, mask))
        masks.append(mask)
        weights.append(label != 2)
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 255.0
    y = torch.from_numpy(np.stack(masks)).float()[:, None]
    w = torch.from_numpy(np.stack(weights)).float()[:, None]
    return x, y, w
