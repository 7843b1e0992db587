"""Multi-head attention with relative position terms (paper Sec. 3.2, Eq. 1).

Attention logits between query position i and key position j of one epipolar line are

    a_ij = q_i . k_j  +  q_i . k_r(i - j)  +  q_r(i - j) . k_j

where ``k_r``, ``q_r`` are the key and query projections of the relative encoding of the
distance ``i - j`` (the published network projects the encoding with the query and key
weights, biases included). The published code builds a W x W x C tensor of encodings per
layer; here each relative term is one matrix product against the (2W - 1)-row table followed
by a zero-copy diagonal gather, so nothing grows with W x W x C.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _gather_relative(scores: Tensor) -> Tensor:
    """Pick ``scores[..., a, W - 1 - a + b]`` for every (a, b): ... x W x (2W-1) -> ... x W x W.

    A strided view (row a starts W - 1 - a elements into the row), so no copy is made.
    """
    scores = scores.contiguous()
    *batch, w, m = scores.shape
    if m != 2 * w - 1:
        raise ValueError(f"expected a last dimension of {2 * w - 1}, got {m}")
    size = (*batch, w, w)
    stride = (*scores.stride()[:-2], m - 1, 1)
    return scores.as_strided(size, stride, scores.storage_offset() + w - 1)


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
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dim, embed_dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * embed_dim))
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, x: Tensor) -> Tensor:
        """B x L x E -> B x heads x L x head_dim."""
        b, length, _ = x.shape
        return x.view(b, length, self.num_heads, self.head_dim).transpose(1, 2)

    def forward(
        self,
        query: Tensor,
        key: Tensor | None = None,
        pos_table: Tensor | None = None,
        causal: bool = False,
        need_output: bool = True,
        need_logits: bool = False,
    ) -> tuple[Tensor | None, Tensor | None]:
        """Attend from ``query`` lines to ``key`` lines (self-attention when ``key`` is None).

        Args:
            query: B x W x E features, one epipolar line per batch entry.
            key: B x W x E features the query attends to (keys and values), or None.
            pos_table: (2W - 1) x E relative encodings from
                :func:`~endostereo.sttr.position_encoding.relative_sine_table`, or None.
            causal: forbid key positions j > i (the last cross-attention: x_R <= x_L).
            need_output: compute the attended values (False: logits only).
            need_logits: also return the logits summed over heads (the raw attention).

        Returns:
            (output B x W x E or None, logits B x W x W or None).
        """
        e = self.embed_dim
        w_q, w_k, w_v = self.in_proj_weight.split(e)
        b_q, b_k, b_v = self.in_proj_bias.split(e)
        scaling = float(self.head_dim) ** -0.5
        source = query if key is None else key
        q = self._heads(F.linear(query, w_q, b_q) * scaling)
        k = self._heads(F.linear(source, w_k, b_k))
        logits = q @ k.transpose(-1, -2)  # B x heads x W x W
        if pos_table is not None:
            heads = lambda t: t.view(-1, self.num_heads, self.head_dim).transpose(0, 1)  # noqa: E731
            k_r = heads(F.linear(pos_table, w_k, b_k))
            # Query-side term needs q_r at distance i - j indexed by key j: with the table
            # reversed, row (W - 1 + i - j) holds it, which is again a diagonal gather.
            q_r_reversed = heads(F.linear(pos_table.flip(0), w_q, b_q) * scaling)
            logits = logits + _gather_relative(q @ k_r.transpose(-1, -2))
            logits = logits + _gather_relative(k @ q_r_reversed.transpose(-1, -2)).transpose(-1, -2)
        if causal:
            w = logits.shape[-1]
            forbidden = torch.ones(w, w, dtype=torch.bool, device=logits.device).triu(1)
            logits = logits.masked_fill(forbidden, float("-inf"))
        raw = logits.sum(dim=1) if need_logits else None
        if not need_output:
            return None, raw
        v = self._heads(F.linear(source, w_v, b_v))
        out = logits.softmax(dim=-1) @ v  # B x heads x W x head_dim
        out = out.transpose(1, 2).reshape(query.shape[0], query.shape[1], e)
        return self.out_proj(out), raw
