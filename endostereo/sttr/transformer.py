"""Alternating self- and cross-attention along epipolar lines (paper Sec. 3.2).

Every image row is an independent sequence: the transformer never mixes rows, so it runs over
any subset of rows at a time. :meth:`Transformer.forward` takes the left and right features of
the same rows and returns the raw attention of the last cross-attention layer.
"""
from __future__ import annotations

import contextlib
import os

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from endostereo.sttr import fused_attention
from endostereo.sttr.attention import RelativeMultiheadAttention, RelativeProjections

#: With ``gradient_checkpointing="auto"``, recompute the attention layers in the backward pass
#: only when the attention maps they would keep exceed this share of the device's memory.
#: Recomputing costs a fraction of a training step and saves most of its peak memory
#: (docs/benchmarks.md, "Training step time").
AUTO_CHECKPOINT_MEMORY_SHARE = 0.25


def device_memory_bytes(device: torch.device) -> int:
    """Memory ``device`` offers: the GPU's free memory, or for the CPU this machine's physical
    memory capped by the container's limit (cgroup v2 ``memory.max`` or v1 ``limit_in_bytes``)."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 8 << 30
    for limit_file in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = open(limit_file).read().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return total


class SelfAttentionLayer(nn.Module):
    """Pre-norm self-attention with a residual connection: ``x + attn(norm1(x))``."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.self_attn = RelativeMultiheadAttention(dim, heads)
        self.norm1 = nn.LayerNorm(dim)

    def forward(self, feat: Tensor, rel: RelativeProjections | None) -> Tensor:
        """feat: B x W x C (left and right lines stacked along B)."""
        return feat + self.self_attn(self.norm1(feat), rel=rel)


class CrossAttentionLayer(nn.Module):
    """Cross-attention: the right image is updated first, the left image then attends to the
    updated right features (normalised by ``norm2``). In the last layer the left update only
    needs its logits, under the mask x_R <= x_L, which are the raw attention."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.cross_attn = RelativeMultiheadAttention(dim, heads)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, left: Tensor, right: Tensor, rel: RelativeProjections | None, last: bool
                ) -> tuple[Tensor, Tensor]:
        """left, right: B x W x C. Returns the updated (left, right), or, when ``last``,
        (B x W_left x W_right raw attention summed over heads, updated right)."""
        left_n = self.norm1(left)
        right = right + self.cross_attn(self.norm1(right), left_n, rel=None if rel is None else rel.reversed())
        right_n = self.norm2(right)
        if last:
            return self.cross_attn(left_n, right_n, rel=rel, causal=True, logits_only=True), right
        return left + self.cross_attn(left_n, right_n, rel=rel), right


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
        #: True, False, or "auto": by the memory the kept attention maps need (:meth:`checkpoints`).
        self.gradient_checkpointing: bool | str = False
        self.heads = heads
        self.dim = dim

    def kept_attention_bytes(self, rows: int, width: int, itemsize: int = 4, fused: bool = False) -> int:
        """Estimated memory the attention layers keep for the backward pass when ``rows`` left
        lines (and as many right lines) of ``width`` positions are trained without
        checkpointing.

        On torch's operators, two heads x W x W maps per attention over both images' lines per
        layer. With the fused CPU kernel (``fused``), which keeps no W x W map, about six W x C
        tensors per line and attention: its q, k, v and output, the normalised input and the
        residual. An upper bound for the attention layers alone: what follows them (optimal
        transport, the last causal logits, the context adjustment, the losses) keeps more."""
        attentions_per_layer, images = 2, 2
        per_line = 6 * width * self.dim * itemsize if fused else 2 * self.heads * width * width * itemsize
        return per_line * attentions_per_layer * images * rows * len(self.self_attn_layers)

    def checkpoints(self, rows: int, width: int, device: torch.device, dtype: torch.dtype = torch.float32) -> bool:
        """Whether this forward pass recomputes its layers in backward (only while training)."""
        if not self.training or self.gradient_checkpointing is False:
            return False
        if self.gradient_checkpointing == "auto":
            fused = fused_attention.trains_on(device, dtype, self.dim // self.heads)
            kept = self.kept_attention_bytes(rows, width, fused=fused)
            return kept > AUTO_CHECKPOINT_MEMORY_SHARE * device_memory_bytes(device)
        return bool(self.gradient_checkpointing)

    def project_positions(self, pos_table: Tensor | None) -> list[tuple[RelativeProjections | None, ...]]:
        """Per layer, the (self, cross) projections of the encoding table; once per forward."""
        if pos_table is None:
            return [(None, None)] * len(self.self_attn_layers)
        return [(s.self_attn.project_positions(pos_table), c.cross_attn.project_positions(pos_table))
                for s, c in zip(self.self_attn_layers, self.cross_attn_layers)]

    def forward(self, left: Tensor, right: Tensor, rel: list[tuple[RelativeProjections | None, ...]],
                recompute: bool | None = None) -> Tensor:
        """left, right: B x W x C features of the same B lines; rel from
        :meth:`project_positions`; ``recompute``: checkpoint the layers (None: decide by
        :meth:`checkpoints` for these B lines; a caller running a frame in chunks decides for
        all its lines). Returns B x W x W raw attention (dim 1 left, dim 2 right)."""
        rows = left.shape[0]
        feat = torch.cat([left, right], dim=0)
        last_index = len(self.self_attn_layers) - 1
        use_checkpoint = self.checkpoints(rows, left.shape[1], left.device, left.dtype) if recompute is None else recompute
        # The recomputation in backward must take the path the forward pass took (kernel or
        # torch's operators), wherever the backward pass is called from.
        kernel_on = fused_attention.switched_on()

        def recompute_context():
            return contextlib.nullcontext(), fused_attention.enabled(kernel_on)

        for idx, (self_layer, cross_layer) in enumerate(zip(self.self_attn_layers, self.cross_attn_layers)):
            rel_self, rel_cross = rel[idx]
            last = idx == last_index
            if use_checkpoint:
                feat = checkpoint(self_layer, feat, rel_self, use_reentrant=False, context_fn=recompute_context)
                a, b = checkpoint(cross_layer, feat[:rows], feat[rows:], rel_cross, last, use_reentrant=False,
                                  context_fn=recompute_context)
            else:
                feat = self_layer(feat, rel_self)
                a, b = cross_layer(feat[:rows], feat[rows:], rel_cross, last)
            if last:
                return a
            feat = torch.cat([a, b], dim=0)
        raise ValueError("the transformer needs at least one layer")
