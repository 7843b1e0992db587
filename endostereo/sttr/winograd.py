"""A 3 x 3 convolution by Winograd's minimal filtering, F(4 x 4, 3 x 3), at CPU inference.

The full-resolution convolution of the tokenizer (128 -> 128 channels over both images) is the
largest single cost of an STTR frame on the CPU. Winograd's algorithm computes each 4 x 4 block
of its outputs with 36 products per channel pair instead of 144: the input's 6 x 6 blocks and
the weights are transformed (``B^T d B``, ``G g G^T``), multiplied position by position over
the channels (36 matrix products), and transformed back (``A^T m A``). The transforms and the
products are C (``winograd.c``, built by :mod:`endostereo.sttr.kernel_build`); the weight
transform runs once per state of the weights, in float64.

Accuracy: the same convolution within float32 rounding, with a larger constant than the direct
algorithm's (figures: docs/sttr.md, "Memory and speed"); ``tests/test_sttr_winograd.py``
bounds the error from the transform matrices.
"""
from __future__ import annotations

import ctypes
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from endostereo.sttr.kernel_build import winograd_library
from endostereo.sttr.runtime import parameter_state

#: G of F(4 x 4, 3 x 3) for the interpolation points 0, 1, -1, 1/2, -2 and infinity (B^T and A^T
#: are written out in ``winograd.c``).
G = torch.tensor([[1, 0, 0], [1 / 3, 1 / 3, 1 / 3], [-1 / 3, 1 / 3, -1 / 3], [-16 / 15, -8 / 15, -4 / 15],
                  [1 / 15, -2 / 15, 4 / 15], [0, 0, 1]], dtype=torch.float64)
#: Output rows per strip: 4 block rows keep a strip's transformed blocks (2 x 160 x 36 x 128
#: floats per block row at 640 px) near the caches.
STRIP_ROWS = 16
#: Input channels below which oneDNN's direct algorithm stays: narrower products do not pay for
#: the transforms. With 64 (the shipped model's features) Winograd is faster by a few percent of a
#: frame (docs/sttr.md, "What each choice is worth"); below that it was not measured.
MIN_CHANNELS = 64
#: False runs every convolution on oneDNN's direct algorithm (benchmarks/sttr_choices.py measures
#: what the transforms are worth).
SWITCHED_ON = True


def lanes(channels: int) -> int | None:
    """The widest build of the transforms that writes ``channels`` output channels here (a
    multiple of its lanes), or None."""
    for width in (16, 8):
        if channels % width == 0 and winograd_library(width) is not None:
            return width
    return None


def usable(x: Tensor, out_channels: int) -> bool:
    """Whether STTR's convolutions take the Winograd path for ``x`` (N x C_in x H x W) into
    ``out_channels`` channels: float32 on the CPU, channels-last, no gradient recorded, no
    autocast, at least :data:`MIN_CHANNELS` input channels, output channels in a multiple of 8."""
    return (SWITCHED_ON and not torch.is_grad_enabled() and x.device.type == "cpu" and x.dtype == torch.float32
            and not torch.is_autocast_enabled("cpu") and x.dim() == 4 and x.shape[1] >= MIN_CHANNELS
            and x.is_contiguous(memory_format=torch.channels_last)
            and lanes(out_channels) is not None)


def transformed_weight(weight: Tensor) -> Tensor:
    """``G g G^T`` for every channel pair: weight C_out x C_in x 3 x 3 -> 36 x C_in x C_out
    (position ``6a + b`` of the 6 x 6 block first; each the right factor of one product),
    computed in float64 and returned in the weight's dtype."""
    if weight.dim() != 4 or weight.shape[-2:] != (3, 3):
        raise ValueError(f"transformed_weight takes a C_out x C_in x 3 x 3 weight, got {tuple(weight.shape)}")
    g = G.to(weight.device)
    u = torch.einsum("ak,oikl,bl->abio", g, weight.detach().double(), g)
    return u.reshape(36, weight.shape[1], weight.shape[0]).to(weight.dtype).contiguous()


def cached_weight(conv: nn.Conv2d) -> Tensor:
    """:func:`transformed_weight` of ``conv``'s weight, computed once per state of the weight
    (an optimiser step or ``load_state_dict`` changes its version or storage)."""
    stamp = parameter_state(conv.weight)
    cached = getattr(conv, "_winograd_weight", None)
    if cached is None or cached[0] != stamp:
        cached = (stamp, transformed_weight(conv.weight))
        conv._winograd_weight = cached
    return cached[1]


@dataclass(frozen=True)
class Destination:
    """Where the outputs of channels ``c0 ... c0 + C - 1`` of the products go: output (n, r, col, c)
    to ``tensor``'s storage at ``offset + n sn + r sr + col sc + c`` (floats), for rows in
    [r_lo, r_hi) and columns in [col_lo, col_hi) of the convolution's output (its input's size)."""

    tensor: Tensor
    c0: int
    channels: int
    offset: int
    strides: tuple[int, int, int]
    rows: tuple[int, int]
    cols: tuple[int, int]
    bias: Tensor | None = None
    accumulate: bool = False
    relu: bool = False


def _check(x: Tensor, u: Tensor, strip_rows: int) -> None:
    if not x.is_contiguous(memory_format=torch.channels_last) or x.dtype != torch.float32 or x.dim() != 4 \
            or u.dim() != 3 or u.shape[0] != 36 or u.shape[1] != x.shape[1] or not u.is_contiguous() \
            or u.dtype != torch.float32:
        raise ValueError(f"the Winograd convolution needs a channels-last float32 N x C_in x H x W map and "
                         f"36 x C_in x C_out float32 transformed weights (transformed_weight), got "
                         f"{tuple(x.shape)} and {tuple(u.shape)}")
    if strip_rows <= 0 or strip_rows % 4:
        raise ValueError(f"strip_rows must be a positive multiple of 4 (one block is 4 rows), got {strip_rows}")


def _check_destination(d: Destination, x: Tensor, in_place: bool) -> None:
    """Refuse a destination the C code could not write safely: it writes through raw pointers, so
    every write must land inside ``d.tensor``, and only :func:`run`'s in-place mode may share x."""
    n, _, h, w = x.shape
    sn, sr, sc = d.strides
    (r_lo, r_hi), (c_lo, c_hi) = d.rows, d.cols
    if d.tensor.dtype != torch.float32 or min(d.strides) < 0 or r_hi <= r_lo or c_hi <= c_lo:
        raise ValueError(f"a Winograd destination needs a float32 map, strides >= 0 and rows and columns to "
                         f"write, got {d.tensor.dtype}, strides {d.strides}, rows {d.rows}, columns {d.cols}")
    if d.bias is not None and (d.bias.dtype != torch.float32 or d.bias.shape != (d.channels,)
                               or not d.bias.is_contiguous()):
        raise ValueError(f"a Winograd destination's bias must be {d.channels} contiguous float32 values, got "
                         f"{tuple(d.bias.shape)} {d.bias.dtype}")
    if not in_place and d.tensor.untyped_storage().data_ptr() == x.untyped_storage().data_ptr():
        raise ValueError("a Winograd destination shares its input's memory: pass in_place=True (conv3x3_)")
    first = d.offset + r_lo * sr + c_lo * sc
    last = d.offset + (n - 1) * sn + (r_hi - 1) * sr + (c_hi - 1) * sc + d.channels - 1
    if not (d.tensor.is_contiguous(memory_format=torch.channels_last) or d.tensor.is_contiguous()) \
            or r_lo < 0 or c_lo < 0 or r_hi > h or c_hi > w or first < 0 or last >= d.tensor.numel():
        raise ValueError(f"a Winograd destination writes outside its {tuple(d.tensor.shape)} map: rows "
                         f"{d.rows}, columns {d.cols}, offset {d.offset}, strides {d.strides}")


def run(x: Tensor, u: Tensor, destinations: list[Destination], in_place: bool = False,
        strip_rows: int = STRIP_ROWS, vector_lanes: int | None = None,
        input_affine: tuple[Tensor, Tensor] | None = None) -> None:
    """The convolution of ``x`` (N x C_in x H x W, channels-last float32, zero padding 1) with
    ``u = transformed_weight(weight)``, its outputs sent to ``destinations``. ``in_place``: the
    destinations overwrite x itself; each strip's input blocks are then transformed before any of
    its outputs are written, and the strip's last row is kept as it was, since the next strip's
    blocks still read it (their row above). Without ``in_place`` no destination may share x's
    memory. Every tensor is on the CPU; the C code writes through raw pointers, so every write is
    checked to land inside its destination first (:func:`_check_destination`). ``vector_lanes``:
    the build to run (8 or 16; None: the widest that runs here). ``input_affine``: (scale, shift), C_in floats each: the convolution reads
    ``relu(scale x + shift)`` per channel instead of x (a normalisation and ReLU folded into its
    input; the zero padding stays zero)."""
    _check(x, u, strip_rows)
    n, c_in, h, w = x.shape
    c_out = u.shape[2]
    width = min(lanes(d.channels) or 0 for d in destinations)
    if vector_lanes is not None:
        if winograd_library(vector_lanes) is None or any(d.channels % vector_lanes for d in destinations):
            raise ValueError(f"no {vector_lanes}-lane Winograd build runs these destinations here")
        width = vector_lanes
    if not width or c_out % width or any(d.c0 % width or d.c0 + d.channels > c_out for d in destinations):
        raise ValueError(f"Winograd destinations need output channels in a multiple of 8 within the {c_out} "
                         f"of the weights (a multiple of the build's lanes): "
                         f"{[(d.c0, d.channels) for d in destinations]}")
    tensors = [x, u] + [d.tensor for d in destinations] + [d.bias for d in destinations if d.bias is not None]
    if any(t.device.type != "cpu" for t in tensors):
        raise ValueError("the Winograd convolution runs on CPU tensors only")
    for d in destinations:
        _check_destination(d, x, in_place)
    kernels = winograd_library(width)
    scale = shift = None
    if input_affine is not None:
        scale, shift = (t.detach().float().contiguous() for t in input_affine)
        if scale.device.type != "cpu" or shift.device.type != "cpu":
            raise ValueError("input_affine must be CPU tensors")
        if scale.shape != (c_in,) or shift.shape != (c_in,):
            raise ValueError(f"input_affine needs two vectors of {c_in} values, got {tuple(scale.shape)} and "
                             f"{tuple(shift.shape)}")
    threads = torch.get_num_threads()
    tile_cols = (w + 3) // 4
    above = None
    for r0 in range(0, h, strip_rows):
        tile_rows = (min(strip_rows, h - r0) + 3) // 4
        tiles = n * tile_rows * tile_cols
        v = torch.empty(tiles, 36, c_in)
        kernels.transform_in(x.data_ptr(), 0 if above is None else above.data_ptr(), v.data_ptr(), n, h, w, c_in,
                             r0, tile_rows, tile_cols, 0 if scale is None else scale.data_ptr(),
                             0 if shift is None else shift.data_ptr(), threads)
        m = torch.empty(tiles, 36, c_out)
        kernels.products(v.data_ptr(), u.data_ptr(), m.data_ptr(), tiles, c_in, c_out, threads)
        del v
        if in_place:
            strip_last = r0 + strip_rows - 1
            above = x[:, :, strip_last].permute(0, 2, 1).clone(memory_format=torch.contiguous_format) \
                if strip_last < h - 1 else None
        for d in destinations:
            kernels.transform_out(m.data_ptr(), c_out, d.c0, d.tensor.data_ptr(), d.offset, *d.strides,
                                  0 if d.bias is None else d.bias.data_ptr(), n, d.channels, r0, tile_rows,
                                  tile_cols, *d.rows, *d.cols, int(d.accumulate), int(d.relu), threads)


def _whole(y: Tensor, c0: int = 0, **kw) -> Destination:
    """All of channels-last ``y`` (N x C x H x W) as a destination for channels c0 ... c0 + C - 1."""
    n, c, h, w = y.shape
    return Destination(y, c0, c, 0, (h * w * c, w * c, c), (0, h), (0, w), **kw)


def conv3x3_(x: Tensor, u: Tensor, strip_rows: int = STRIP_ROWS,
             input_affine: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """``F.conv2d(x, weight, padding=1)`` written over ``x`` (C_in = C_out), from
    ``u = transformed_weight(weight)``; with ``input_affine`` (scale, shift) the convolution of
    ``relu(scale x + shift)`` (:func:`run`). Returns x."""
    if u.shape[2] != x.shape[1]:
        raise ValueError(f"conv3x3_ writes over its input: it needs as many output as input channels, "
                         f"got {u.shape[2]} and {x.shape[1]}")
    run(x, u, [_whole(x)], in_place=True, strip_rows=strip_rows, input_affine=input_affine)
    return x


def batch_norm_affine(x: Tensor, weight: Tensor, bias: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """(scale, shift) per channel that normalise ``x`` (N x C x H x W, channels-last float32) with
    its own batch statistics as :class:`~endostereo.sttr.norm.BatchStatNorm2d` does:
    ``scale x + shift = weight (x - mean) / sqrt(var + eps) + bias``, the biased variance. The
    moments are summed in float64 by one pass of C (closer to a float64 normalisation than
    torch's float32 one: the values differ from :meth:`~BatchStatNorm2d.forward` within float32
    rounding)."""
    n, c, h, w = x.shape
    width = lanes(c)
    if width is None or not x.is_contiguous(memory_format=torch.channels_last) or x.dtype != torch.float32:
        raise ValueError(f"batch_norm_affine needs a channels-last float32 map with channels in a multiple of 8, "
                         f"got {tuple(x.shape)}, {x.dtype}")
    threads = torch.get_num_threads()
    sums = torch.zeros(threads, 2, c, dtype=torch.float64)
    winograd_library(width).moments(x.data_ptr(), n * h * w, c, sums.data_ptr(), threads)
    total, squares = sums.sum(0)
    count = n * h * w
    mean = total / count
    var = (squares / count - mean * mean).clamp(min=0.0)
    scale = weight.detach().double() / torch.sqrt(var + eps)
    shift = bias.detach().double() - mean * scale
    return scale.float(), shift.float()


def conv3x3(x: Tensor, u: Tensor, bias: Tensor | None = None, relu: bool = False, add_to: Tensor | None = None,
            strip_rows: int = STRIP_ROWS, vector_lanes: int | None = None) -> Tensor:
    """``F.conv2d(x, weight, bias, padding=1)`` from ``u = transformed_weight(weight)``, then
    ``+= add_to``'s values and ReLU as asked: a new channels-last N x C_out x H x W map, or, with
    ``add_to`` (channels-last, that shape, not x), ``add_to`` itself, updated in place."""
    n, _, h, w = x.shape
    c_out = u.shape[2]
    if add_to is None:
        y = torch.empty(n, c_out, h, w, memory_format=torch.channels_last)
    else:
        if add_to.shape != (n, c_out, h, w) or not add_to.is_contiguous(memory_format=torch.channels_last) \
                or add_to.data_ptr() == x.data_ptr():
            raise ValueError(f"add_to must be a channels-last {(n, c_out, h, w)} map other than x, "
                             f"got {tuple(add_to.shape)}")
        y = add_to
    bias = None if bias is None else bias.detach().float().contiguous()
    run(x, u, [_whole(y, bias=bias, accumulate=add_to is not None, relu=relu)], strip_rows=strip_rows,
        vector_lanes=vector_lanes)
    return y
