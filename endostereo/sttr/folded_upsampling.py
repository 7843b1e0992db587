"""The tokenizer's last transposed convolution and the first full-resolution convolution as one
convolution per output phase (inference).

STTR's full-resolution step is ``conv1(cat(crop(convT(x)), image))``: a 3 x 3 transposed
convolution with stride 2 (128 -> 128 channels, half to full resolution) and a 3 x 3
convolution (131 -> 128). Nothing non-linear lies between them, so for every output phase
(row parity, column parity) their composition is one ordinary convolution of the half-resolution
``x`` with a 2 x 2, 2 x 3, 3 x 2 or 3 x 3 kernel: 25 taps per 2 x 2 outputs instead of the 9 of
the transposed convolution plus 36 of the convolution, and no full-resolution 128-channel
intermediate. PyTorch runs its CPU transposed convolution at a fraction of an ordinary
convolution's rate, so the fold pays (docs/sttr.md, "What each choice is worth").

Exact up to float32 rounding: ``conv1`` zero-pads the cropped up-sampled map, while the folded
kernels see the transposed convolution's values (and its bias) just outside the crop; those
one-pixel rings are computed and their contribution removed from the border outputs.

Coordinates: ``o`` indexes the transposed convolution's full output (size 2n + 1 for n inputs),
``p = o - top`` the centre crop, ``o = 2r + phase``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from endostereo.sttr import winograd

#: Half-resolution rows per strip of the phases' Winograd convolution (4 C1 product channels
#: per block: a strip's products stay near the caches).
PHASE_STRIP_ROWS = 16


def phase_kernels(w_up: Tensor, w_t: Tensor) -> dict[tuple[int, int], Tensor]:
    """The folded kernel of every output phase.

    Args:
        w_up: C1 x C x 3 x 3, the convolution's weights for the up-sampled channels.
        w_t: C x C x 3 x 3, the transposed convolution's weights (in x out x kh x kw).

    Returns:
        ``{(phase_y, phase_x): C1 x C x kh x kw}`` with kh = 2 for phase 0 and 3 for phase 1:
        output ``2r + phase`` reads inputs ``r - 1 ... r - 1 + kh - 1``.
    """
    kernels = {}
    for py in (0, 1):
        for px in (0, 1):
            kh, kw = 2 + py, 2 + px
            k = w_up.new_zeros(w_up.shape[0], w_t.shape[0], kh, kw)
            # input r + s feeds output 2r + phase through conv tap tau and transposed tap t when
            # phase + tau - t = 2s
            for tau_y in (-1, 0, 1):
                for t_y in (0, 1, 2):
                    sy2 = py + tau_y - t_y
                    if sy2 % 2:
                        continue
                    for tau_x in (-1, 0, 1):
                        for t_x in (0, 1, 2):
                            sx2 = px + tau_x - t_x
                            if sx2 % 2:
                                continue
                            k[:, :, sy2 // 2 + 1, sx2 // 2 + 1] += w_up[:, :, tau_y + 1, tau_x + 1] @ w_t[:, :, t_y, t_x].T
            kernels[(py, px)] = k
    return kernels


def winograd_phase_weight(kernels: dict[tuple[int, int], Tensor]) -> Tensor:
    """The four phase kernels as one 3 x 3 convolution of the unpadded half-resolution input
    (C_in -> 4 C1 channels, phase (py, px) at block ``2 py + px``; a 2-tap side's kernel takes
    taps -1 and 0, its +1 tap zero), Winograd-transformed (:func:`winograd.transformed_weight`)."""
    blocks = []
    for py in (0, 1):
        for px in (0, 1):
            k = kernels[(py, px)]
            full = k.new_zeros(*k.shape[:2], 3, 3)
            full[:, :, :k.shape[2], :k.shape[3]] = k
            blocks.append(full)
    return winograd.transformed_weight(torch.cat(blocks))


def _phase_layout(py: int, px: int, top: int, left: int, height: int, width: int) -> tuple[int, ...]:
    """For phase (py, px): the first crop row and column it writes (p0y, p0x), the first
    half-resolution row and column that reach the crop (r0y, r0x) and how many (ny, nx)."""
    # crop positions p = 2r + phase - top: the first has parity (phase - top) mod 2
    p0y, p0x = (py - top) % 2, (px - left) % 2
    r0y, r0x = (p0y + top - py) // 2, (p0x + left - px) // 2
    ny, nx = (height - p0y + 1) // 2, (width - p0x + 1) // 2
    return p0y, p0x, r0y, r0x, ny, nx


def _phases_winograd(x: Tensor, u: Tensor, out: Tensor, top: int, left: int, height: int, width: int) -> bool:
    """Adds the four phases to ``out`` (N x C1 x H x W, channels-last) by one Winograd
    convolution of x; False, with nothing done, where it cannot run (a phase reading beyond x's
    last row or column, output channels not a multiple of 8, or the convolution not
    :func:`winograd.usable` here)."""
    n, m = x.shape[-2:]
    c1 = out.shape[1]
    if not out.is_contiguous(memory_format=torch.channels_last) or u.shape[2] != 4 * c1 \
            or u.shape[1] != x.shape[1] or not winograd.usable(x, c1):
        return False
    layouts = {(py, px): _phase_layout(py, px, top, left, height, width) for py in (0, 1) for px in (0, 1)}
    if any(r0y < 0 or r0x < 0 or r0y + ny > n or r0x + nx > m for _, _, r0y, r0x, ny, nx in layouts.values()):
        return False
    row, col = width * c1, c1
    destinations = [
        winograd.Destination(out, (2 * py + px) * c1, c1, (py - top) * row + (px - left) * col,
                             (height * row, 2 * row, 2 * col), (r0y, r0y + ny), (r0x, r0x + nx), accumulate=True)
        for (py, px), (_, _, r0y, r0x, ny, nx) in layouts.items()]
    winograd.run(x, u, destinations, strip_rows=PHASE_STRIP_ROWS)
    return True


def _transposed_row(x: Tensor, w_t: Tensor, o: int) -> Tensor:
    """Row ``o`` of ``conv_transpose2d(x, w_t, stride=2)`` without bias, N x C x (2m + 1); zero
    outside the output. Only the one or two input rows that reach it are convolved."""
    n = x.shape[-2]
    if o < 0 or o > 2 * n:
        return x.new_zeros(x.shape[0], w_t.shape[1], 2 * x.shape[-1] + 1)
    lo, hi = max(0, -(-(o - 2) // 2)), min(n - 1, o // 2)
    return F.conv_transpose2d(x[:, :, lo:hi + 1], w_t, stride=2)[:, :, o - 2 * lo]


def _ring(x: Tensor, w_t: Tensor, b_t: Tensor, top: int, left: int, height: int, width: int) -> tuple[Tensor, ...]:
    """The transposed convolution's output (bias included) on the one-pixel ring around the
    crop: rows -1 and H over columns -1 ... W, columns -1 and W over rows -1 ... H."""
    def rows(o: int) -> Tensor:  # N x C x (W + 2), crop columns -1 ... W
        return F.pad(_transposed_row(x, w_t, o), (1, 1))[:, :, left:left + width + 2] + b_t[:, None]

    def cols(o: int) -> Tensor:  # N x C x (H + 2), crop rows -1 ... H
        col = _transposed_row(x.transpose(-1, -2), w_t.transpose(-1, -2), o)
        return F.pad(col, (1, 1))[:, :, top:top + height + 2] + b_t[:, None]

    return rows(top - 1), rows(top + height), cols(left - 1), cols(left + width)


def _border_correction(ring: tuple[Tensor, ...], w_up: Tensor, height: int, width: int) -> tuple[Tensor, ...]:
    """What the folded kernels added from the ring, at the border outputs: rows 0 and H-1
    (N x C1 x W) and columns 0 and W-1 of rows 1 ... H-2 (N x C1 x (H-2))."""
    top_r, bottom_r, left_c, right_c = ring
    n, c = top_r.shape[:2]

    def strip_rows(ring_row: Tensor, rows: slice, at: int) -> Tensor:
        s = top_r.new_zeros(n, c, 3, width + 2)
        s[:, :, at] = ring_row
        other = [r for r in range(3) if r != at]
        s[:, :, other, 0] = left_c[:, :, rows]
        s[:, :, other, -1] = right_c[:, :, rows]
        return F.conv2d(s, w_up)[:, :, 0]

    top = strip_rows(top_r, slice(1, 3), 0)                      # crop rows 0, 1
    bottom = strip_rows(bottom_r, slice(height - 1, height + 1), 2)  # crop rows H-2, H-1
    side = top_r.new_zeros(n, c, height, 3)
    side[:, :, :, 0] = left_c[:, :, 1:height + 1]
    left = F.conv2d(side, w_up)[:, :, :, 0]
    side = top_r.new_zeros(n, c, height, 3)
    side[:, :, :, 2] = right_c[:, :, 1:height + 1]
    right = F.conv2d(side, w_up)[:, :, :, 0]
    return top, bottom, left, right


def folded_upsample_conv(x: Tensor, images: Tensor, w_t: Tensor, b_t: Tensor, w_conv: Tensor,
                         memory_format: torch.memory_format = torch.channels_last,
                         kernels: dict[tuple[int, int], Tensor] | None = None,
                         winograd_weight: Tensor | None = None) -> Tensor:
    """``conv2d(cat([centre_crop(conv_transpose2d(x, w_t, b_t, stride=2)), images]), w_conv, padding=1)``.

    Args:
        x: N x C x n x m half-resolution features.
        images: N x 3 x H x W, H <= 2n + 1 and W <= 2m + 1 (the crop is centred).
        w_t, b_t: C x C x 3 x 3 and C, the transposed convolution (stride 2, no padding).
        w_conv: C1 x (C + 3) x 3 x 3, the convolution (padding 1, no bias): up-sampled channels
            first, then the image's.
        kernels: ``phase_kernels(w_conv[:, :C], w_t)`` when the caller keeps them (they depend
            on the weights only); None: built here.
        winograd_weight: ``winograd_phase_weight(kernels)``, kept by the caller: the phases then
            run as one Winograd convolution where it runs here (:mod:`endostereo.sttr.winograd`).

    Returns:
        N x C1 x H x W in ``memory_format``.
    """
    c = w_t.shape[1]
    height, width = images.shape[-2:]
    n, m = x.shape[-2:]
    top, left = (2 * n + 1 - height) // 2, (2 * m + 1 - width) // 2
    if top < 0 or left < 0:
        raise ValueError(f"features of {n} x {m} do not up-sample to an image of {height} x {width}")
    w_up, w_img = w_conv[:, :c], w_conv[:, c:]
    # The interior sees all 9 taps of the transposed convolution's bias.
    bias = torch.einsum("oc...,c->o", w_up, b_t)
    out = F.conv2d(images, w_img, bias, padding=1).contiguous(memory_format=memory_format)
    if winograd_weight is None or not _phases_winograd(x, winograd_weight, out, top, left, height, width):
        x_pad = F.pad(x, (1, 1, 1, 1))
        for (py, px), kernel in (kernels if kernels is not None else phase_kernels(w_up, w_t)).items():
            p0y, p0x, r0y, r0x, ny, nx = _phase_layout(py, px, top, left, height, width)
            phase = F.conv2d(x_pad, kernel)
            out[:, :, p0y::2, p0x::2] += phase[:, :, r0y:r0y + ny, r0x:r0x + nx]
            del phase
    top_c, bottom_c, left_c, right_c = _border_correction(_ring(x, w_t, b_t, top, left, height, width),
                                                          w_up, height, width)
    out[:, :, 0] -= top_c
    out[:, :, height - 1] -= bottom_c
    out[:, :, 1:height - 1, 0] -= left_c
    out[:, :, 1:height - 1, width - 1] -= right_c
    return out
