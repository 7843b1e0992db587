"""Alternating self- and cross-attention along epipolar lines (paper Sec. 3.2).

Every image row is an independent sequence: the transformer never mixes rows, so it runs over
any subset of rows at a time. :meth:`Transformer.forward` takes the left and right features of
the same rows and returns the raw attention of the last cross-attention layer.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from endostereo.sttr.attention import RelativeMultiheadAttention


class SelfAttentionLayer(nn.Module):
    """Pre-norm self-attention with a residual connection: ``x + attn(norm1(x))``."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.self_attn = RelativeMultiheadAttention(dim, heads)
        self.norm1 = nn.LayerNorm(dim)

    def forward(self, feat: Tensor, pos_table: Tensor | None) -> Tensor:
        """feat: B x W x C (left and right lines stacked along B)."""
        out, _ = self.self_attn(self.norm1(feat), pos_table=pos_table)
        return feat + out


class CrossAttentionLayer(nn.Module):
    """Cross-attention: the right image is updated first, the left image then attends to the
    updated right features (normalised by ``norm2``). In the last layer the left update only
    needs its logits, under the mask x_R <= x_L, which are the raw attention."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.cross_attn = RelativeMultiheadAttention(dim, heads)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, left: Tensor, right: Tensor, pos_table: Tensor | None, last: bool
                ) -> tuple[Tensor, Tensor, Tensor | None]:
        """left, right: B x W x C. Returns updated (left, right) and, when ``last``, the
        B x W_left x W_right raw attention summed over heads."""
        left_n = self.norm1(left)
        right_n = self.norm1(right)
        # For a right query the relative distance is reversed (x_L - x_R).
        pos_right = None if pos_table is None else pos_table.flip(0)
        right_update, _ = self.cross_attn(right_n, left_n, pos_table=pos_right)
        right = right + right_update
        right_n = self.norm2(right)
        if last:
            _, raw = self.cross_attn(left_n, right_n, pos_table=pos_table, causal=True,
                                     need_output=False, need_logits=True)
            return left, right, raw
        left_update, _ = self.cross_attn(left_n, right_n, pos_table=pos_table)
        return left + left_update, right, None


class Transformer(nn.Module):
    """N alternating self- and cross-attention layers.

    ``norm`` is declared by the published network (and present in its checkpoints) but never
    applied in its forward pass; it is kept so published weights load strictly.
    """

    def __init__(self, dim: int = 128, heads: int = 8, num_layers: int = 6) -> None:
        super().__init__()
        self.self_attn_layers = nn.ModuleList(SelfAttentionLayer(dim, heads) for _ in range(num_layers))
        self.cross_attn_layers = nn.ModuleList(CrossAttentionLayer(dim, heads) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim)
        self.gradient_checkpointing = False

    def forward(self, left: Tensor, right: Tensor, pos_table: Tensor | None) -> Tensor:
        """left, right: B x W x C features of the same B lines. Returns B x W x W raw attention
        (dim 1 left position, dim 2 right position)."""
        rows = left.shape[0]
        feat = torch.cat([left, right], dim=0)
        raw = None
        last_index = len(self.self_attn_layers) - 1
        for idx, (self_layer, cross_layer) in enumerate(zip(self.self_attn_layers, self.cross_attn_layers)):
            last = idx == last_index
            if self.gradient_checkpointing and self.training:
                feat = checkpoint(self_layer, feat, pos_table, use_reentrant=False)
                left, right, raw = checkpoint(cross_layer, feat[:rows], feat[rows:], pos_table, last,
                                              use_reentrant=False)
            else:
                feat = self_layer(feat, pos_table)
                left, right, raw = cross_layer(feat[:rows], feat[rows:], pos_table, last)
            if not last:
                feat = torch.cat([left, right], dim=0)
        return raw
