"""High-level inference on RGB images: input checks, normalisation, exact or fast mode."""
from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from endostereo.errors import InputError
from endostereo.sttr import fused_attention
from endostereo.sttr.model import DEFAULT_ROW_BUDGET_MB, MIN_SIZE_PX, STTR
from endostereo.sttr.runtime import keep_freed_memory

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
Mode = Literal["exact", "fast"]


@dataclass(frozen=True)
class Prediction:
    """STTR output for the left image, H x W float32 each.

    Attributes:
        disparity_px: disparity x_left - x_right, px.
        occlusion_prob: probability that the pixel is occluded in the right image.
        confidence: matching mass in the 3 px window of the raw disparity, in [0, 1]
            (the optimal-transport probability that the pixel matches where it was placed).
    """

    disparity_px: np.ndarray
    occlusion_prob: np.ndarray
    confidence: np.ndarray


def check_pair(left: np.ndarray, right: np.ndarray) -> None:
    """Raise :class:`InputError` unless both are H x W x 3 images of one size, >= 128 px, finite."""
    for name, img in (("left", left), ("right", right)):
        if not isinstance(img, np.ndarray):
            raise InputError(f"{name} image must be a numpy array, got {type(img).__name__}")
        if img.ndim != 3 or img.shape[2] != 3:
            raise InputError(f"{name} image must be H x W x 3 (RGB), got shape {img.shape}")
        if img.shape[0] < MIN_SIZE_PX or img.shape[1] < MIN_SIZE_PX:
            raise InputError(
                f"{name} image is {img.shape[1]} x {img.shape[0]} px; STTR needs at least {MIN_SIZE_PX} px on each side"
            )
        if img.dtype.kind == "f" and not np.isfinite(img).all():
            raise InputError(f"{name} image has non-finite values (NaN or inf)")
    if left.shape != right.shape:
        raise InputError(f"left and right images differ in size: {left.shape[1]}x{left.shape[0]} vs {right.shape[1]}x{right.shape[0]}")


def normalise(image: np.ndarray, device: torch.device) -> torch.Tensor:
    """H x W x 3 RGB (uint8, or float in 0..255) -> 1 x 3 x H x W float32, ImageNet-normalised."""
    t = torch.from_numpy(np.ascontiguousarray(image)).to(device=device, dtype=torch.float32)
    t = t.permute(2, 0, 1)[None] / 255.0
    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    return (t - mean) / std


def bfloat16_is_fast(device: torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 matrices in hardware: a CUDA GPU with bfloat16
    support, or a CPU with AMX-BF16 or AVX512-BF16. Elsewhere bfloat16 is emulated: a 2048 x 2048
    product took 3.7x as long as in float32 on such a CPU (docs/benchmarks.md)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    try:
        caps = torch.cpu.get_capabilities()
    except (AttributeError, RuntimeError):  # torch builds without the capability query
        return False
    return bool(caps.get("amx_bf16") or caps.get("avx512_bf16"))


def precision_context(mode: Mode, device: torch.device):
    """``exact``: float32 throughout. ``fast``: bfloat16 autocast for convolutions and matrix
    products (AMX on recent x86 CPUs, tensor cores on CUDA); the regression stays float32.
    Fast mode warns where it is slower than exact: where bfloat16 is emulated, and on CPUs where
    exact mode's attention runs in the fused float32 kernel (:mod:`endostereo.sttr.fused_attention`;
    with AMX too, 640 x 512: docs/benchmarks.md)."""
    if mode == "exact":
        return contextlib.nullcontext()
    if mode == "fast":
        if not bfloat16_is_fast(device):
            warnings.warn(f"{device.type} has no bfloat16 matrix units (AMX or AVX512-BF16 on CPUs): "
                          "mode 'fast' runs slower than 'exact' here", RuntimeWarning, stacklevel=2)
        elif device.type == "cpu" and fused_attention.available():
            warnings.warn("mode 'exact' runs attention in a fused float32 kernel on this CPU and is faster than "
                          "'fast' here, bfloat16 units included; 'fast' is for CUDA", RuntimeWarning, stacklevel=2)
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    raise InputError(f"mode must be 'exact' or 'fast', got {mode!r}")


@torch.no_grad()
def predict(model: STTR, left: np.ndarray, right: np.ndarray, stride: int | None = 3, mode: Mode = "exact",
            row_budget_mb: float = DEFAULT_ROW_BUDGET_MB) -> Prediction:
    """Disparity, occlusion probability and confidence of a rectified RGB pair.

    Args:
        model: an STTR in eval mode (see :func:`endostereo.sttr.load`).
        left, right: H x W x 3 RGB images (uint8 or float 0..255), rectified.
        stride: attention stride (ignored for STTR-light, which is fixed at 4).
        mode: "exact" (float32) or "fast" (bfloat16 matrix products).
        row_budget_mb: memory budget of one chunk of rows in the transformer.
    """
    check_pair(left, right)
    keep_freed_memory()
    device = next(model.parameters()).device
    if model.fixed_stride is not None:
        stride = model.fixed_stride
    with precision_context(mode, device):
        out = model(normalise(left, device), normalise(right, device), stride=stride, row_budget_mb=row_budget_mb)
    as_np = lambda t: t[0].float().cpu().numpy().astype(np.float32)  # noqa: E731
    return Prediction(as_np(out["disparity"]), as_np(out["occlusion"]), as_np(out["confidence"]))
