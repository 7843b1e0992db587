"""Multi-head attention with relative position terms (paper Sec. 3.2, Eq. 1).

Attention logits between query position i and key position j of one epipolar line are

    a_ij = q_i . k_j  +  q_i . k_r(i - j)  +  q_r(i - j) . k_j

where ``k_r``, ``q_r`` are the key and query projections of the relative encoding of the
distance ``i - j`` (the published network projects the encoding with the query and key
weights, biases included). The published code builds a W x W x C tensor of encodings in every
layer; here the encodings are projected once per forward pass ((2W - 1) x C), each relative
term is one matrix product against that table followed by a zero-copy diagonal gather, and the
softmax and value product run fused in ``scaled_dot_product_attention`` with the relative
terms as its additive bias. Nothing grows with W x W x C.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from endostereo.sttr import fused_attention
from endostereo.sttr.runtime import project


#: Query positions per block of :func:`banded_relative` in float32: each block needs W + BLOCK - 1
#: table rows instead of 2W - 1, at the cost of one matrix product per block, which pays in
#: float32 (docs/sttr.md, "What each choice is worth"). In bfloat16 the products are cheap enough
#: that one block is fastest.
RELATIVE_BLOCK = 64


def banded_relative(x: Tensor, table: Tensor, block: int | None = None, out: Tensor | None = None,
                    accumulate: bool = False) -> Tensor:
    """``out[h, b, a, j] = x[h, b, a] . table[h, W - 1 - a + j]`` for a, j < W.

    For every block of ``block`` positions a, only the W + block - 1 table rows the block
    reaches are multiplied (a full product would compute 2W - 1 columns of which W are used);
    the band is then read with a zero-copy diagonal view.

    Args:
        x: heads x B x W x d (any strides).
        table: heads x (2W - 1) x d.
        out: heads x B x W x W tensor (any strides: a transposed view of a contiguous buffer
            writes the result transposed at no extra cost) to write or add to, or None.
        accumulate: add to ``out`` instead of overwriting it.
    Returns:
        ``out`` (a new contiguous tensor when None was given).
    """
    h, b, w, d = x.shape
    if block is None:
        block = RELATIVE_BLOCK if x.dtype == torch.float32 else w
    if out is None:
        out = x.new_zeros(h, b, w, w) if accumulate else x.new_empty(h, b, w, w)
    for p0 in range(0, w, block):
        p1 = min(p0 + block, w)
        n = p1 - p0
        lo, hi = w - p1, 2 * w - 1 - p0  # table rows reached by positions p1 - 1 ... p0
        scores = torch.bmm(x[:, :, p0:p1].reshape(h, b * n, d), table[:, lo:hi].transpose(1, 2)).view(h, b, n, hi - lo)
        band = scores.as_strided((h, b, n, w), (scores.stride(0), scores.stride(1), hi - lo - 1, 1), scores.storage_offset() + n - 1)
        if accumulate:
            out[:, :, p0:p1] += band
        else:
            out[:, :, p0:p1] = band
    return out


def _banded_relative_grad(grad: Tensor, x: Tensor, table: Tensor, block: int) -> tuple[Tensor, Tensor]:
    """Gradients of :func:`banded_relative` for ``grad`` = d loss / d out (heads x B x W x W).

    Per block the band of ``grad`` is written back into the block's (W + block - 1)-column
    product and the two products are differentiated as products: no W x W x d tensor, and no
    scatter into the whole storage as autograd's generic strided-view gradient would do.
    """
    h, b, w, d = x.shape
    grad = grad.to(x.dtype)
    grad_x = torch.empty(h, b, w, d, dtype=x.dtype, device=x.device)
    grad_table = torch.zeros_like(table)
    for p0 in range(0, w, block):
        p1 = min(p0 + block, w)
        n = p1 - p0
        lo, hi = w - p1, 2 * w - 1 - p0
        d_scores = grad.new_zeros(h, b, n, hi - lo)
        d_scores.as_strided((h, b, n, w), (d_scores.stride(0), d_scores.stride(1), hi - lo - 1, 1), n - 1).copy_(
            grad[:, :, p0:p1])
        d_scores = d_scores.view(h, b * n, hi - lo)
        grad_x[:, :, p0:p1] = torch.bmm(d_scores, table[:, lo:hi].to(x.dtype)).view(h, b, n, d)
        grad_table[:, lo:hi] += torch.bmm(d_scores.transpose(1, 2), x[:, :, p0:p1].reshape(h, b * n, d)).to(table.dtype)
    return grad_x, grad_table


def _block_for(x: Tensor) -> int:
    return RELATIVE_BLOCK if x.dtype == torch.float32 else x.shape[2]


def relative_bias(q: Tensor, k: Tensor, k_r: Tensor, q_r_flipped: Tensor) -> Tensor:
    """The value of :class:`RelativeBias` without recording a gradient (no autograd overhead:
    at inference it runs about a thousand times per frame)."""
    h, b, w, _ = q.shape
    block = _block_for(q)
    bias = q.new_empty(h, b, w, w)
    # Writing the key-indexed term straight into the transposed buffer costs one pass; a
    # separate band copy and transpose cost two (and reading transposed is slower still).
    banded_relative(k, q_r_flipped, block=block, out=bias.transpose(-1, -2))
    banded_relative(q, k_r, block=block, out=bias, accumulate=True)
    return bias


class RelativeBias(torch.autograd.Function):
    """``bias[h, b, i, j] = q[h, b, i] . k_r[h, W-1-i+j] + k[h, b, j] . q_r_flipped[h, W-1-j+i]``,
    the two relative terms of one attention, with a gradient of its own.

    Forward is the in-place band writing of :func:`banded_relative`. Autograd's own gradient of
    those strided writes zero-fills and scatters whole buffers per block (a third of a training
    step at 512 x 128); this backward is one band copy and two products per block.
    """

    @staticmethod
    def forward(ctx, q: Tensor, k: Tensor, k_r: Tensor, q_r_flipped: Tensor) -> Tensor:
        """q, k: heads x B x W x d (any strides); k_r, q_r_flipped: heads x (2W-1) x d.
        Returns heads x B x W x W."""
        ctx.block = _block_for(q)
        ctx.save_for_backward(q, k, k_r, q_r_flipped)
        return relative_bias(q, k, k_r, q_r_flipped)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, ...]:
        q, k, k_r, q_r_flipped = ctx.saved_tensors
        grad_q, grad_k_r = _banded_relative_grad(grad, q, k_r, ctx.block)
        grad_k, grad_q_r = _banded_relative_grad(grad.transpose(-1, -2).contiguous(), k, q_r_flipped, ctx.block)
        return grad_q, grad_k, grad_k_r, grad_q_r


@dataclass(frozen=True)
class RelativeProjections:
    """The relative encodings projected by one attention module's query and key weights.

    Attributes:
        k_r: heads x (2W-1) x head_dim, key projection of the table rows (distance W-1-m).
        q_r_flipped: heads x (2W-1) x head_dim, query projection of the rows in reverse order
            (distance m-W+1), already scaled by head_dim ** -0.5: the order the position-data
            term reads it in.
        k_r_flipped, q_r: the same two in the other order, for :meth:`reversed`.
        k_r_t, q_r_t, k_r_flipped_t, q_r_flipped_t: ``k_r`` and ``q_r`` (and their flips)
            channel-major for the fused CPU kernel (:mod:`endostereo.sttr.fused_attention`),
            or None where it does not run.
    """

    k_r: Tensor
    q_r_flipped: Tensor
    k_r_flipped: Tensor
    q_r: Tensor
    k_r_t: Tensor | None = None
    q_r_t: Tensor | None = None
    k_r_flipped_t: Tensor | None = None
    q_r_flipped_t: Tensor | None = None

    @staticmethod
    def of(k_r: Tensor, q_r: Tensor) -> "RelativeProjections":
        """From the projections of the table rows in table order (flips made once, here)."""
        k_r_flipped, q_r_flipped = k_r.flip(1), q_r.flip(1)
        if not fused_attention.usable(k_r, k_r.shape[-1]):
            return RelativeProjections(k_r, q_r_flipped, k_r_flipped, q_r)
        t = fused_attention.channel_major_table
        return RelativeProjections(k_r, q_r_flipped, k_r_flipped, q_r, t(k_r), t(q_r), t(k_r_flipped), t(q_r_flipped))

    def reversed(self) -> "RelativeProjections":
        """The projections of the reversed table: distances measured the other way round."""
        return RelativeProjections(self.k_r_flipped, self.q_r, self.k_r, self.q_r_flipped,
                                   self.k_r_flipped_t, self.q_r_flipped_t, self.k_r_t, self.q_r_t)


class RelativeMultiheadAttention(nn.Module):
    """Multi-head attention along epipolar lines with relative position terms.

    Parameter names (``in_proj_weight``, ``in_proj_bias``, ``out_proj``) match
    ``torch.nn.MultiheadAttention`` and the published checkpoints.
    """

    def __init__(self, embed_dim: int, num_heads: int) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError("embed_dim must be divisible by num_heads")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.head_dim = embed_dim // num_heads
        self.scaling = float(self.head_dim) ** -0.5
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dim, embed_dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * embed_dim))
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, x: Tensor) -> Tensor:
        """B x L x E -> B x heads x L x head_dim."""
        b, length, _ = x.shape
        return x.view(b, length, self.num_heads, self.head_dim).transpose(1, 2)

    def project_positions(self, pos_table: Tensor) -> RelativeProjections:
        """(2W-1) x E encodings -> their key and query projections (computed once per forward)."""
        e = self.embed_dim
        w_q, w_k, _ = self.in_proj_weight.split(e)
        b_q, b_k, _ = self.in_proj_bias.split(e)
        heads = lambda t: t.view(-1, self.num_heads, self.head_dim).transpose(0, 1)  # noqa: E731
        return RelativeProjections.of(heads(F.linear(pos_table, w_k, b_k)),
                                      heads(F.linear(pos_table, w_q, b_q) * self.scaling))

    def _relative_bias(self, q: Tensor, k: Tensor, rel: RelativeProjections) -> Tensor:
        """The two relative terms, B x heads x W x W.

        ``q_i . k_r(i - j)`` sits in table row W-1-i+j (:func:`banded_relative` of the queries);
        ``q_r(i - j) . k_j``, with the table reversed, in row W-1+i-j, the same band indexed by
        key j first, so it is computed for the keys and transposed.
        """
        # heads x B x W x head_dim views
        terms = (q.transpose(0, 1), k.transpose(0, 1), rel.k_r, rel.q_r_flipped)
        bias = RelativeBias.apply(*terms) if torch.is_grad_enabled() else relative_bias(*terms)
        return bias.transpose(0, 1)

    @staticmethod
    def _summed_logits(q: Tensor, k: Tensor, rel: RelativeProjections | None, causal: bool) -> Tensor:
        """The raw attention summed over heads, B x W x W, from B x W x E queries and keys.

        Summed over heads, every term is one product over all E channels (``sum_h q_hi . k_hj =
        q_i . k_j``, likewise for the relative terms), so no per-head W x W maps are built.
        """
        logits = q @ k.transpose(-1, -2)
        if rel is not None:
            merged = lambda t: t.transpose(0, 1).reshape(1, t.shape[1], -1)  # noqa: E731 - heads x L x d -> 1 x L x E
            if torch.is_grad_enabled():
                logits = logits + RelativeBias.apply(q[None], k[None], merged(rel.k_r), merged(rel.q_r_flipped))[0]
            else:
                banded_relative(k[None], merged(rel.q_r_flipped), out=logits[None].transpose(-1, -2), accumulate=True)
                banded_relative(q[None], merged(rel.k_r), out=logits[None], accumulate=True)
        if causal:
            w = q.shape[1]
            logits.masked_fill_(torch.ones(w, w, dtype=torch.bool, device=q.device).triu(1), float("-inf"))
        return logits

    def forward(
        self,
        query: Tensor,
        key: Tensor | None = None,
        rel: RelativeProjections | None = None,
        causal: bool = False,
        logits_only: bool = False,
    ) -> Tensor:
        """Attend from ``query`` lines to ``key`` lines (self-attention when ``key`` is None).

        Args:
            query: B x W x E features, one epipolar line per batch entry.
            key: B x W x E features the query attends to (keys and values), or None.
            rel: projected relative encodings (:meth:`project_positions`), or None.
            causal: forbid key positions j > i (the last cross-attention: x_R <= x_L).
            logits_only: return the B x W x W logits summed over heads (the raw attention)
                instead of the attended values.

        Returns:
            B x W x E attended values, or B x W x W raw attention when ``logits_only``.
        """
        e = self.embed_dim
        if rel is not None and rel.k_r_t is not None and not (causal or logits_only) \
                and fused_attention.usable(query, self.head_dim):
            # Inference on the CPU: one product for the projections the input shares, and the
            # relative terms never leave the kernel's registers.
            if key is None:
                q_all, k_all, v_all = project(query, self.in_proj_weight, self.in_proj_bias).split(e, -1)
            else:
                q_all = project(query, self.in_proj_weight[:e], self.in_proj_bias[:e])
                k_all, v_all = project(key, self.in_proj_weight[e:], self.in_proj_bias[e:]).split(e, -1)
            out = fused_attention.relative_attention(q_all, k_all, v_all, rel.k_r_t, rel.q_r_t, self.num_heads,
                                                     scale=self.scaling)
            return project(out, self.out_proj.weight, self.out_proj.bias)
        w_q, w_k, w_v = self.in_proj_weight.split(e)
        b_q, b_k, b_v = self.in_proj_bias.split(e)
        source = query if key is None else key
        q_all = project(query, w_q, b_q) * self.scaling
        k_all = project(source, w_k, b_k)
        if logits_only:
            return self._summed_logits(q_all, k_all, rel, causal)
        v_all = project(source, w_v, b_v)
        if rel is not None and not causal and torch.is_grad_enabled() and fused_attention.trainable(query, self.head_dim):
            # Training on the CPU: the kernel and its own backward keep q, k, v instead of the
            # heads x W x W bias, logits and probabilities torch's operators would keep.
            out = fused_attention.RelativeAttention.apply(q_all, k_all, v_all, rel.k_r, rel.q_r, self.num_heads)
            return self.out_proj(out)
        q, k = self._heads(q_all), self._heads(k_all)
        bias = None
        if rel is not None:
            bias = self._relative_bias(q, k, rel)
        if causal:
            w = query.shape[1]
            forbidden = torch.ones(w, w, dtype=torch.bool, device=query.device).triu(1)
            mask = torch.zeros(w, w, dtype=q.dtype, device=query.device).masked_fill(forbidden, float("-inf"))
            bias = mask if bias is None else bias + mask
        v = self._heads(v_all)
        if bias is not None:
            bias = bias.to(q.dtype)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=1.0)
        return self.out_proj(out.transpose(1, 2).reshape(query.shape[0], query.shape[1], e))
