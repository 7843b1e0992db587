"""Process-level settings that make STTR inference fast on CPUs.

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
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

import torch

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
_applied = False


def keep_freed_memory(mmap_threshold_bytes: int = 96 << 20, trim_threshold_bytes: int = 1 << 31) -> bool:
    """Ask glibc to serve allocations below ``mmap_threshold_bytes`` from its heap, to keep up
    to ``trim_threshold_bytes`` of freed memory, and to give every thread the same heap.
    Idempotent; returns False where glibc is not the allocator (macOS, Windows, musl), where
    nothing changes."""
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = (mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold_bytes)) == 1
          and mallopt(_M_TRIM_THRESHOLD, int(trim_threshold_bytes)) == 1
          and mallopt(_M_ARENA_MAX, 1) == 1)
    _applied = ok
    return ok


def activation_format() -> torch.memory_format:
    """Memory layout for the convolutions' activations: channels-last when no gradient is
    being recorded, NCHW when one is.

    oneDNN's forward convolutions are fastest on channels-last input (about 1.8x in float32 and
    3.5x in bfloat16 for the full-resolution layers), but PyTorch's CPU backward of a
    channels-last convolution is not: a 131 -> 128 channel 3 x 3 convolution on 4 x 128 x 512
    took 0.47 s forward and 3.2 s backward in channels-last, 0.63 s and 1.5 s in NCHW
    (AMD EPYC, 2 threads; docs/benchmarks.md, "Training step time")."""
    return torch.contiguous_format if torch.is_grad_enabled() else torch.channels_last
