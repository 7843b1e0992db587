"""Process-level allocator settings for STTR inference and training on CPUs (glibc only).

STTR allocates and frees tensors of tens of MB in every layer. glibc serves allocations above
its mmap threshold (at most 32 MB by default) with fresh pages from the kernel and returns them
on free, so every layer would pay page faults on memory it just released. :func:`keep_freed_memory`
raises the threshold, turns trimming off and gives every thread the same heap (one arena), so
freed blocks are reused, not accumulated (with an arena per thread, memory freed in one thread's
arena would be invisible to another's). At inference the largest tensors (full-resolution feature maps: 128 float32
channels of one 640 x 512 image are 168 MB) stay above the threshold and come from the kernel:
there are few of them per frame, so their page faults cost little, and blocks that large left in
the heap fragment it. Training frees and reallocates its full-resolution activations in every
step, so there every block stays in the heap (:data:`TRAINING_MMAP_THRESHOLD_BYTES`).
What each setting is worth, with machine and date: docs/sttr.md, "What each choice is worth".
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

import torch
import torch.nn.functional as F
from torch import Tensor

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
#: mallopt takes a C int; glibc reads -1 as the largest size: the heap is never trimmed.
_NEVER_TRIM = -1
#: Inference: blocks below this come from the heap, the few full-resolution maps above it from the kernel.
MMAP_THRESHOLD_BYTES = 96 << 20
#: Training: every block comes from the heap. A training step allocates and frees its
#: full-resolution activations and their gradients (134 MB each at 512 x 128, batch 2, published
#: configuration) every step; kept in the heap they cost no page faults after the first steps, for
#: a higher peak (docs/sttr.md, "What each choice is worth").
TRAINING_MMAP_THRESHOLD_BYTES = 1 << 30
_applied_threshold = 0


def keep_freed_memory(training: bool = False) -> bool:
    """Ask glibc to serve allocations below :data:`MMAP_THRESHOLD_BYTES` (``training``:
    :data:`TRAINING_MMAP_THRESHOLD_BYTES`) from its heap, never to return freed heap memory to
    the kernel, and to give every thread the same heap.

    Cheap after the first call; a training call after an inference one raises the threshold,
    never the other way round (a process that trained keeps the training setting). Returns
    False where glibc is not the allocator (macOS, Windows, musl), where nothing changes."""
    global _applied_threshold
    threshold = TRAINING_MMAP_THRESHOLD_BYTES if training else MMAP_THRESHOLD_BYTES
    if _applied_threshold >= threshold:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = (mallopt(_M_MMAP_THRESHOLD, int(threshold)) == 1
          and mallopt(_M_TRIM_THRESHOLD, _NEVER_TRIM) == 1
          and mallopt(_M_ARENA_MAX, 1) == 1)
    if ok:
        _applied_threshold = threshold
    return ok


def applied_mmap_threshold_bytes() -> int:
    """The mmap threshold :func:`keep_freed_memory` set in this process (0: not yet, or not glibc)."""
    return _applied_threshold


def parameter_state(*params: Tensor) -> tuple:
    """What identifies the values of ``params``: storage, version, dtype and device of each. An
    optimiser step or ``load_state_dict`` changes it, so a value derived from the weights and
    kept under it (a folded or transformed kernel) is rebuilt when they change."""
    return tuple((p.data_ptr(), p._version, p.dtype, p.device) for p in params)


def activation_format() -> torch.memory_format:
    """Memory layout for the convolutions' activations: channels-last when no gradient is
    being recorded, NCHW when one is.

    oneDNN's forward convolutions are faster on channels-last input, but PyTorch's CPU backward
    of a channels-last convolution is slower than that of an NCHW one, so a step that records a
    gradient runs NCHW throughout (docs/sttr.md, "What each choice is worth")."""
    return torch.contiguous_format if torch.is_grad_enabled() else torch.channels_last


#: Rows of a projection below which it stays on torch's matrix product (oneDNN's setup costs
#: more than it saves there).
ONEDNN_MIN_ROWS = 1024


def project(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """``F.linear(x, weight, bias)``: x ... x C_in, weight C_out x C_in, bias C_out; returns
    ... x C_out.

    At float32 inference on the CPU the rows run as oneDNN's 1 x 1 convolution over a
    channels-last view. torch's CPU linear runs on MKL's matrix product, which on AMD CPUs takes
    a path at under half the rate oneDNN reaches on the same rows (the figures: docs/sttr.md,
    "What each choice is worth"). The products are the same; only the summation
    order differs, so results agree within float32 rounding. With a gradient, on other devices
    or dtypes, under autocast, or for few rows, this is ``F.linear``.
    """
    rows = x.numel() // max(1, x.shape[-1])
    if (torch.is_grad_enabled() or x.device.type != "cpu" or x.dtype != torch.float32 or weight.dtype != x.dtype
            or torch.is_autocast_enabled("cpu") or rows < ONEDNN_MIN_ROWS or not torch.backends.mkldnn.is_available()):
        return F.linear(x, weight, bias)
    c_in, c_out = x.shape[-1], weight.shape[0]
    pixels = x.reshape(1, 1, rows, c_in).permute(0, 3, 1, 2)  # N x C x 1 x rows, channels-last strides
    # Straight to oneDNN: with one thread, F.conv2d would pick torch's own slow convolution.
    out = torch.mkldnn_convolution(pixels, weight.view(c_out, c_in, 1, 1), bias, [0, 0], [1, 1], [1, 1], 1)
    return out.permute(0, 2, 3, 1).reshape(*x.shape[:-1], c_out)
