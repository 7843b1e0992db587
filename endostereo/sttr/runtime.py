"""Process-level settings that make STTR inference and training fast on CPUs.

STTR allocates and frees tensors of tens of MB in every layer. glibc serves allocations above
its mmap threshold (at most 32 MB by default) with fresh pages from the kernel and returns them
on free, so every layer pays page faults on memory it just released; keeping freed memory in the
heap removes that (about 30 % of the transformer's time at 640 x 512 on the development machine,
docs/benchmarks.md). Freed blocks are reused, not accumulated, as long as every thread allocates
from the same heap: with glibc's default of one arena per thread, memory freed in one thread's
arena is invisible to another's, and the peak at 640 x 512 varied between 1.6 and 2.8 GB from run
to run (one arena: 1.5 - 2.0 GB). The largest tensors (full-resolution feature maps: 128 channels
at 640 x 512 are 168 MB) still come from the kernel: there are few of them per frame, so their page
faults cost little, and blocks that large left in the heap fragment it (peak at 640 x 512 with an
mmap threshold of 1 GB: 1.52 - 1.77 GB; of 96 MB: 1.35 - 1.43 GB, the time within the noise).
Training is the other way round: it frees and reallocates its full-resolution activations in every
step, so there all blocks stay in the heap (:data:`TRAINING_MMAP_THRESHOLD_BYTES`).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

import torch

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
#: mallopt takes a C int; glibc reads -1 as the largest size: the heap is never trimmed.
_NEVER_TRIM = -1
#: Inference: blocks below this come from the heap, the few full-resolution maps above it from the kernel.
MMAP_THRESHOLD_BYTES = 96 << 20
#: Training: every block comes from the heap. A training step allocates and frees its
#: full-resolution activations and their gradients (134 MB each at 512 x 128, batch 2) every
#: step; served by the kernel they cost 0.5 - 1.1 million page faults and 1.2 - 2.5 s of system
#: time per step, kept in the heap under 0.07 million from the third step on (published
#: configuration, 512 x 128, batch 2, AMX machine; docs/benchmarks.md, "Training step time"),
#: for a peak about 0.6 GB higher.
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


def activation_format() -> torch.memory_format:
    """Memory layout for the convolutions' activations: channels-last when no gradient is
    being recorded, NCHW when one is.

    oneDNN's forward convolutions are fastest on channels-last input (about 1.8x in float32 and
    3.5x in bfloat16 for the full-resolution layers), but PyTorch's CPU backward of a
    channels-last convolution is not: a 131 -> 128 channel 3 x 3 convolution on 4 x 128 x 512
    took 0.47 s forward and 3.2 s backward in channels-last, 0.63 s and 1.5 s in NCHW
    (AMD EPYC, 2 threads; docs/benchmarks.md, "Training step time")."""
    return torch.contiguous_format if torch.is_grad_enabled() else torch.channels_last
