"""STTR's attention with its relative position terms in one compiled CPU pass, and its backward.

For B lines of W positions and E = heads x d channels (d a multiple of 8) the kernel computes,
per line and head, ``out_i = sum_j softmax_j(q_i . (k_j + k_r[m]) + k_j . q_r[m]) v_j`` with
``m = W-1-i+j`` indexing the (2W - 1) relative distances, in float32, q and q_r already scaled: the
attention of the paper's Eq. 1 with both relative terms. torch's operators need those terms as a
heads x W x W bias (two table products, their bands copied into one buffer and read back by the
fused softmax). The kernel in ``fused_attention.c`` builds each row of logits from the keys and
both tables (stored channel-major, :func:`channel_major_table`) in registers instead, so the bias
never reaches memory and no W x W map exists: the transformer can run on larger chunks of rows.

In training, :class:`RelativeAttention` runs the same forward pass and a backward kernel that
recomputes each line's logits from q, k and the tables, so autograd keeps q, k, v and the two
tables (W x E and (2W - 1) x d per head) instead of the W x W bias, logits and probabilities of
every attention, and no band is copied. Results equal torch's operators' within float32 rounding
and the explicit W x W formula in float64 (tests); the speed and memory this buys: docs/sttr.md,
"What each choice is worth".

The kernel is compiled at first use (:mod:`endostereo.sttr.kernel_build`: its two widths, the
compiler, the cache); where it cannot run here, attention runs on torch's operators.
"""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

import torch
from torch import Tensor

from endostereo.sttr.kernel_build import (DISABLE_ENV, WIDTHS, available, builds, cache_dir, compiler, lanes_for,
                                          library, padded_width, query_block)
from endostereo.sttr.kernel_build import build_for as _build_for

__all__ = ["DISABLE_ENV", "MAX_TRAINING_HEAD_DIM", "WIDTHS", "RelativeAttention", "available", "builds", "cache_dir",
           "channel_major_table", "compiler", "enabled", "lanes_for", "library", "relative_attention",
           "relative_attention_backward", "switched_on", "table_front", "table_length", "trainable", "trains_on",
           "usable"]

_switched_on: ContextVar[bool] = ContextVar("endostereo_fused_attention", default=True)

def table_front(width: int) -> int:
    """Zeros before each channel's table rows (``table_front`` in the C source): 16 to 31, so that
    a block's last queries may read up to 15 rows before row 0 and row ``width - 1`` sits at 15
    mod 16, where the 16-lane build's aligned loads expect it."""
    return 16 + (16 - width) % 16


def channel_major_table(table: Tensor) -> Tensor:
    """heads x (2W-1) x d projected encodings -> the kernel's layout, heads x d x T channel-major:
    per channel :func:`table_front` zeros, the 2W - 1 rows, zeros up to T (:func:`table_length`,
    a multiple of 16: the last key vectors of either build read past row 2W - 2), 64-byte aligned."""
    heads, rows, d = table.shape
    width = (rows + 1) // 2
    front = table_front(width)
    out = torch.zeros(heads * d * table_length(width) + 16, dtype=table.dtype, device=table.device)
    offset = (-out.data_ptr() // out.element_size()) % 16  # the 16-lane build loads 64-byte vectors
    out = out[offset:offset + heads * d * table_length(width)].view(heads, d, table_length(width))
    out[:, :, front:front + rows] = table.transpose(1, 2)
    return out


def table_length(width: int) -> int:
    """Floats per channel of :func:`channel_major_table`: front, 2W - 1 rows and the reads of the
    last key block past them (W rounded up to 32, plus 32), rounded up to 16."""
    return (table_front(width) + width + (width + 31) // 32 * 32 + 32 + 15) // 16 * 16


#: Largest head dimension the backward kernel keeps in registers (the published 128 / 8 is 16).
MAX_TRAINING_HEAD_DIM = 64


def _runs_on(device: torch.device, dtype: torch.dtype, head_dim: int) -> bool:
    """What both passes need: float32 on the CPU, no reduced-precision autocast, a head
    dimension that is a multiple of 8, the kernel switched on and built."""
    return (device.type == "cpu" and dtype == torch.float32 and head_dim % 8 == 0
            and not torch.is_autocast_enabled("cpu") and _switched_on.get(True) and available())


def usable(q: Tensor, head_dim: int) -> bool:
    """Whether the kernel can compute this attention at inference: float32 on the CPU (no
    reduced-precision autocast), no gradient wanted, a head dimension that is a multiple of 8."""
    return not torch.is_grad_enabled() and _runs_on(q.device, q.dtype, head_dim)


def trains_on(device: torch.device, dtype: torch.dtype, head_dim: int) -> bool:
    """Whether :class:`RelativeAttention` (the kernel with its backward) trains attention of
    ``dtype`` on ``device``: float32 on the CPU, no autocast, a head dimension that is a multiple
    of 8 up to :data:`MAX_TRAINING_HEAD_DIM`."""
    return head_dim <= MAX_TRAINING_HEAD_DIM and _runs_on(device, dtype, head_dim)


def trainable(q: Tensor, head_dim: int) -> bool:
    """:func:`trains_on` for the device and type of ``q``."""
    return trains_on(q.device, q.dtype, head_dim)


def switched_on() -> bool:
    """The switch :func:`enabled` sets in this context (True by default)."""
    return _switched_on.get(True)


@contextmanager
def enabled(on: bool) -> Iterator[None]:
    """Run the code inside on the kernel (``on``, where it is available) or on torch's operators
    (comparisons, benchmarks); for a whole process set ``ENDOSTEREO_FUSED_ATTENTION=0``. The
    switch is a context variable: threads started inside begin with the default (on)."""
    token = _switched_on.set(on)
    try:
        yield
    finally:
        _switched_on.reset(token)


def _rows(x: Tensor) -> Tensor:
    """``x`` (B x W x C) with unit channel stride and lines of W rows back to back: a column
    block of a projection's output qualifies as it is; anything else is copied to row-major
    (not ``contiguous()``, which may leave any stride on a dimension of size 1)."""
    if x.stride(-1) == 1 and x.stride(0) == x.shape[1] * x.stride(1):
        return x
    return torch.empty(x.shape, dtype=x.dtype).copy_(x)


def relative_attention(q: Tensor, k: Tensor, v: Tensor, k_r_t: Tensor, q_r_t: Tensor, heads: int,
                       scale: float = 1.0, lanes: int | None = None) -> Tensor:
    """softmax(scale q k^T + relative terms) v per head, the attended values before ``out_proj``.

    Args:
        q: B x W x E queries, k, v: B x W x E keys and values (column blocks of one projection's
            output, e.g. ``qkv.split(E, -1)``, are read in place).
        k_r_t: the key projections of the encoding table in the kernel's layout
            (:func:`channel_major_table` of ``RelativeProjections.k_r``).
        q_r_t: the same of the scaled query projections ``RelativeProjections.q_r``.
        heads: number of heads; d = E / heads must be a multiple of 8.
        scale: factor on q (head_dim ** -0.5 for unscaled queries).
        lanes: the build to run (:func:`builds`); None: the widest that takes these heads.

    Returns:
        B x W x E float32.
    """
    if library(8) is None:
        raise RuntimeError("the fused attention kernel is not available on this machine")
    b, w, e = q.shape
    d = e // heads
    if d * heads != e or d % 8:
        raise ValueError(f"head dimension must be a multiple of 8, got {e} channels over {heads} heads")
    expected = (heads, d, table_length(w))
    if tuple(k_r_t.shape) != expected or tuple(q_r_t.shape) != expected:
        raise ValueError(f"tables must be {expected} (channel_major_table of {2 * w - 1} rows), got "
                         f"{tuple(k_r_t.shape)} and {tuple(q_r_t.shape)}")
    tensors = (q, k, v, k_r_t, q_r_t)
    if k.shape != q.shape or v.shape != q.shape:
        raise ValueError(f"q, k and v must be B x W x E alike, got {tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}")
    if not all(t.dtype == torch.float32 and t.device.type == "cpu" for t in tensors):
        raise ValueError("the kernel takes float32 CPU tensors, got "
                         + ", ".join(f"{t.dtype} on {t.device}" for t in tensors))
    q, k, v = _rows(q), _rows(k), _rows(v)
    if v.stride() != k.stride():
        k, v = k.contiguous(), v.contiguous()
    k_r_t, q_r_t = k_r_t.contiguous(), q_r_t.contiguous()
    out = torch.empty(b, w, e, dtype=torch.float32)
    lanes = _build_for(d, lanes)
    wp = padded_width(w, lanes)
    qb = query_block(lanes)
    per_thread = d * wp + w * d + qb * wp + d * qb
    threads, scratch = _threads_and_scratch(per_thread)
    library(lanes)[0](q.data_ptr(), k.data_ptr(), v.data_ptr(), k_r_t.data_ptr(), q_r_t.data_ptr(), out.data_ptr(),
       w, e, heads, k_r_t.shape[-1], q.stride(1), k.stride(1), scale, b * heads, threads,
       scratch.data_ptr(), per_thread)
    return out


def _threads_and_scratch(per_thread: int) -> tuple[int, Tensor]:
    """The kernels' thread count (torch's) and a scratch buffer of ``per_thread`` floats each."""
    threads = max(1, torch.get_num_threads())
    return threads, torch.empty(threads, per_thread, dtype=torch.float32)


def relative_attention_backward(q: Tensor, k: Tensor, v: Tensor, k_r: Tensor, q_r: Tensor, grad_out: Tensor,
                                heads: int, lanes: int | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients of ``relative_attention(q, k, v, channel_major_table(k_r), channel_major_table(q_r),
    heads, scale=1)`` for ``grad_out`` = d loss / d out (B x W x E).

    The logits are recomputed from the inputs, so the forward pass keeps nothing of size W x W.

    Args:
        q, k, v: B x W x E float32 (q already scaled).
        k_r, q_r: heads x (2W - 1) x d projected encodings in table order.
        lanes: the build whose logits to recompute (:func:`builds`); None: the widest.
    Returns:
        (dq, dk, dv) B x W x E and (dk_r, dq_r) heads x (2W - 1) x d.
    """
    if library(8) is None:
        raise RuntimeError("the fused attention kernel is not available on this machine")
    b, w, e = q.shape
    d = e // heads
    if d * heads != e or d % 8 or d > MAX_TRAINING_HEAD_DIM:
        raise ValueError(f"head dimension must be a multiple of 8 up to {MAX_TRAINING_HEAD_DIM}, "
                         f"got {e} channels over {heads} heads")
    if tuple(k_r.shape) != (heads, 2 * w - 1, d) or tuple(q_r.shape) != (heads, 2 * w - 1, d):
        raise ValueError(f"tables must be {(heads, 2 * w - 1, d)}, got {tuple(k_r.shape)} and {tuple(q_r.shape)}")
    q, k, v = _rows(q), _rows(k), _rows(v)
    if v.stride() != k.stride():
        k, v = k.contiguous(), v.contiguous()
    k_r, q_r = k_r.detach().float().contiguous(), q_r.detach().float().contiguous()
    k_r_t, q_r_t = channel_major_table(k_r), channel_major_table(q_r)
    grad_out = grad_out.float().contiguous()
    dq, dk, dv = (torch.empty(b, w, e, dtype=torch.float32) for _ in range(3))
    lanes = _build_for(d, lanes)
    wp = padded_width(w, lanes)
    qb = query_block(lanes)
    wq = (w + qb - 1) // qb * qb
    threads, scratch = _threads_and_scratch(2 * d * wp + (wq + w) * wp + 2 * w * d + d * qb)
    dk_r = torch.zeros(threads, heads, 2 * w - 1, d, dtype=torch.float32)
    dq_r = torch.zeros_like(dk_r)
    library(lanes)[1](q.data_ptr(), k.data_ptr(), v.data_ptr(), grad_out.data_ptr(), k_r_t.data_ptr(),
                       q_r_t.data_ptr(), k_r.data_ptr(), q_r.data_ptr(), dq.data_ptr(), dk.data_ptr(), dv.data_ptr(),
                       dk_r.data_ptr(), dq_r.data_ptr(), w, e, heads, k_r_t.shape[-1], q.stride(1), k.stride(1),
                       b * heads, threads, scratch.data_ptr(), scratch.shape[1])
    return dq, dk, dv, dk_r.sum(0), dq_r.sum(0)


class RelativeAttention(torch.autograd.Function):
    """:func:`relative_attention` (scale 1) with the kernel's own backward: training on the CPU
    keeps q, k, v and the two tables instead of the heads x W x W bias, logits and
    probabilities of every attention, and runs no band copies.

    ``apply(q, k, v, k_r, q_r, heads)``: q, k, v B x W x E (q scaled), k_r, q_r heads x (2W - 1)
    x d in table order; returns B x W x E.
    """

    @staticmethod
    def forward(ctx, q: Tensor, k: Tensor, v: Tensor, k_r: Tensor, q_r: Tensor, heads: int) -> Tensor:
        ctx.heads = heads
        ctx.save_for_backward(q, k, v, k_r, q_r)
        return relative_attention(q, k, v, channel_major_table(k_r.detach()), channel_major_table(q_r.detach()),
                                  heads, scale=1.0)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):
        q, k, v, k_r, q_r = ctx.saved_tensors
        dq, dk, dv, dk_r, dq_r = relative_attention_backward(q, k, v, k_r, q_r, grad_out, ctx.heads)
        return dq, dk, dv, dk_r.to(k_r.dtype), dq_r.to(q_r.dtype), None
