"""STTR: the Stereo Transformer (Li et al., ICCV 2021), and STTR-light.

Forward pass (paper Fig. 2): hourglass features of both images -> attention-stride sampling ->
alternating self-/cross-attention along epipolar lines -> optimal transport -> windowed
winner-take-all raw disparity and occlusion -> up-sampling and context adjustment.

The transformer and regression run on chunks of image rows (every row is an independent
sequence), so peak memory at inference is bounded by ``row_budget_mb`` instead of growing with
H x W x W (in training autograd keeps every chunk's tensors; the chunks then only keep each
attention in cache).
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from endostereo.sttr.config import SttrConfig
from endostereo.sttr.context_adjustment import ContextAdjustmentLayer
from endostereo.sttr.feature_extractor import SppBackbone, Tokenizer
from endostereo.sttr.norm import BatchStatNorm2d
from endostereo.sttr.position_encoding import relative_sine_table
from endostereo.sttr.regression import dustbin_softmax, optimal_transport, sample_line, windowed_disparity
from endostereo.sttr.runtime import activation_format, keep_freed_memory
from endostereo.sttr.transformer import Transformer

#: Smallest input side: the 16 x 16 pyramid pooling at 1/8 resolution needs 128 px.
MIN_SIZE_PX = 128
LIGHT_STRIDE = 4
# A few rows per chunk: the attention of a chunk then stays in cache, which is faster than
# large chunks and bounds memory (docs/benchmarks.md, "STTR inference speed").
DEFAULT_ROW_BUDGET_MB = 48


class RegressionHead(nn.Module):
    """Holds the dustbin logit ``phi`` and the context adjustment layer (``cal``)."""

    def __init__(self, config: SttrConfig) -> None:
        super().__init__()
        self.phi = nn.Parameter(torch.tensor(0.0))
        self.cal = None
        if config.context_adjustment_layer == "cal":
            self.cal = ContextAdjustmentLayer(config.cal_num_blocks, config.cal_feat_dim, config.cal_expansion_ratio)
        self.use_ot = config.regression_head == "ot"

    def match(self, raw_attention: Tensor) -> Tensor:
        """B x W x W raw attention -> B x (W+1) x (W+1) matching probabilities with dustbins."""
        if self.use_ot:
            return optimal_transport(raw_attention, self.phi)
        return dustbin_softmax(raw_attention, self.phi)

    def refine(self, disp: Tensor, occ: Tensor, left: Tensor) -> tuple[Tensor, Tensor]:
        """Up-sample raw disparity/occlusion (N x H' x W', full-res px) to the image by nearest
        neighbour and apply the context adjustment layer. Returns N x H x W each."""
        size = left.shape[-2:]
        disp = F.interpolate(disp[:, None], size=size, mode="nearest")
        occ = F.interpolate(occ[:, None], size=size, mode="nearest")
        if self.cal is None:
            return disp[:, 0], occ[:, 0]
        # Normalised by the statistics of the whole batch, as published.
        mean = disp.mean()
        std = disp.std() + 1e-6
        disp_n, occ = self.cal((disp - mean) / std, (occ - 0.5) / 0.5, left)
        return (disp_n * std + mean)[:, 0], occ[:, 0]


class STTR(nn.Module):
    """The network. Build with :func:`endostereo.sttr.build`.

    Inputs are normalised images (RGB / 255, then ImageNet mean/std), N x 3 x H x W, H, W >= 128.
    """

    def __init__(self, config: SttrConfig) -> None:
        super().__init__()
        self.config = config
        light = config.variant == "light"
        self.backbone = SppBackbone()
        self.tokenizer = Tokenizer(config.channel_dim, full_resolution=not light, growth_rate=16 if light else 4)
        self.transformer = Transformer(config.channel_dim, config.nheads, config.num_attn_layers)
        self.regression_head = RegressionHead(config)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # Kaiming (fan-out) for convolutions, unit/zero affine for norms: the published init.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, (nn.LayerNorm, BatchStatNorm2d)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    @property
    def fixed_stride(self) -> int | None:
        return LIGHT_STRIDE if self.config.variant == "light" else None

    def sampled_indices(self, height: int, width: int, stride: int) -> tuple[Tensor, Tensor]:
        """Full-resolution rows and columns the attention works on.

        STTR: ``s//2, s//2 + s, ...``; STTR-light: ``0, 4, 8, ...`` (its 1/4-resolution features).
        """
        start = self._first_sample(stride)
        return torch.arange(start, height, stride), torch.arange(start, width, stride)

    def _first_sample(self, stride: int) -> int:
        return 0 if self.config.variant == "light" else stride // 2

    def _check_inputs(self, left: Tensor, right: Tensor, stride: int) -> int:
        if left.shape != right.shape or left.dim() != 4 or left.shape[1] != 3:
            raise ValueError(f"left and right must both be N x 3 x H x W, got {tuple(left.shape)} and {tuple(right.shape)}")
        h, w = left.shape[-2:]
        if h < MIN_SIZE_PX or w < MIN_SIZE_PX:
            raise ValueError(f"STTR needs images of at least {MIN_SIZE_PX} x {MIN_SIZE_PX} px, got {w} x {h}")
        if self.fixed_stride is not None:
            if stride not in (None, self.fixed_stride):
                raise ValueError(f"STTR-light works at a fixed stride of {self.fixed_stride}, got {stride}")
            return self.fixed_stride
        if stride is None or int(stride) != stride or stride < 1:
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        return int(stride)

    def forward(
        self,
        left: Tensor,
        right: Tensor,
        stride: int | None = 3,
        disp: Tensor | None = None,
        occ_mask: Tensor | None = None,
        occ_mask_right: Tensor | None = None,
        row_budget_mb: float = DEFAULT_ROW_BUDGET_MB,
    ) -> dict[str, Any]:
        """Disparity and occlusion of the left image.

        Args:
            left, right: N x 3 x H x W normalised images.
            stride: attention stride s (STTR); STTR-light accepts only 4 (or None).
            disp: N x H x W ground-truth disparity (training: gives the matched responses).
            occ_mask, occ_mask_right: N x H x W bool ground-truth occlusion of the left and
                right image (training: gives the dustbin responses).
            row_budget_mb: memory allowed for the attention of one chunk of rows.

        Returns:
            ``disparity`` N x H x W (px), ``occlusion`` N x H x W (probability),
            ``disparity_low_res`` N x H/s x W/s (raw disparity, full-resolution px),
            ``confidence`` N x H x W (matching mass in the 3 px window, up-sampled), and in
            training ``gt_response`` (N x H/s x W/s), ``gt_response_occ_left`` and
            ``gt_response_occ_right`` (1-D, at the occluded pixels), plus ``sampled_rows`` and
            ``sampled_cols``.
        """
        # The allocator settings STTR's speed needs hold for a direct call as for predict (once per process).
        keep_freed_memory(training=torch.is_grad_enabled())
        stride = self._check_inputs(left, right, stride)
        n, _, h, w = left.shape
        rows, cols = (idx.to(left.device) for idx in self.sampled_indices(h, w, stride))
        # Channels-last activations let oneDNN pick its fastest forward convolutions; with a
        # gradient to record, NCHW (whose backward is faster).
        images = torch.cat([left, right], dim=0).contiguous(memory_format=activation_format())
        # The sampled rows and columns (STTR; STTR-light's tokens are its 1/4-resolution map): the
        # tokenizer gives a strided view or normalises just those positions; the one copy is the
        # reshape into lines below, of a ninth of the map at stride 3.
        sample = None if self.config.variant == "light" else (self._first_sample(stride), stride)
        tokens = self.tokenizer(self.backbone(images), images, sample=sample)
        del images
        hs, ws = tokens.shape[-2:]
        # Full-resolution px per sampled position: STTR-light uses exactly 4 even when the
        # 1/4-resolution size was rounded up; STTR the width ratio.
        scale = float(LIGHT_STRIDE) if self.config.variant == "light" else w / float(ws)
        lines = tokens.permute(0, 2, 3, 1).reshape(2 * n * hs, ws, -1)
        del tokens
        left_lines, right_lines = lines[: n * hs], lines[n * hs:]

        pos_table = None
        if self.config.position_encoding == "sine1d_rel":
            pos_scale = 1.0 if self.config.variant == "light" else scale
            pos_table = relative_sine_table(ws, self.config.channel_dim, pos_scale, device=left.device).to(left.dtype)

        def sampled(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.index_select(1, rows).index_select(2, cols).reshape(n * hs, ws)

        occ_lines = sampled(occ_mask)
        occ_right_lines = sampled(occ_mask_right)
        target_lines = None
        if disp is not None:
            x = torch.arange(w, dtype=disp.dtype, device=disp.device)
            target_lines = sampled(x - disp) / scale

        rel = self.transformer.project_positions(pos_table)
        # Chunks of a few rows in training too: the forward pass is a quarter faster when each
        # chunk's attention stays in cache, and autograd keeps the same tensors either way.
        # The projections carry the kernel's tables exactly where the fused kernel will run.
        fused = rel[0][0] is not None and rel[0][0].k_r_t is not None
        chunk = self.rows_per_chunk(ws, row_budget_mb, fused=fused)
        recompute = self.transformer.checkpoints(len(left_lines), ws, left.device, left_lines.dtype)
        disp_low, occ_low, mass, gt, dust_l, dust_r = [], [], [], [], [], []
        for start in range(0, len(left_lines), chunk):
            sl = slice(start, start + chunk)
            raw = self.transformer(left_lines[sl], right_lines[sl], rel, recompute=recompute)
            # Optimal transport and the window regression run in float32 at least (float64 in a
            # float64 model): in bfloat16 the Sinkhorn potentials and the argmax lose too much.
            with torch.autocast(device_type=raw.device.type, enabled=False):
                probs = self.regression_head.match(raw.to(torch.promote_types(raw.dtype, torch.float32)))
            del raw
            match = probs[:, :-1, :-1]
            d, o, m = windowed_disparity(match, None if occ_lines is None else occ_lines[sl])
            disp_low.append(d)
            occ_low.append(o)
            mass.append(m)
            if target_lines is not None:
                gt.append(sample_line(match, target_lines[sl]))
            if occ_lines is not None:
                dust_l.append(probs[:, :-1, -1][occ_lines[sl]])
            if occ_right_lines is not None:
                dust_r.append(probs[:, -1, :-1][occ_right_lines[sl]])

        disp_low_res = torch.cat(disp_low).view(n, hs, ws) * scale
        occ_raw = torch.cat(occ_low).view(n, hs, ws)
        disparity, occlusion = self.regression_head.refine(disp_low_res, occ_raw,
                                                           left.contiguous(memory_format=activation_format()))
        at_least_float32 = torch.promote_types(disparity.dtype, torch.float32)
        disparity, occlusion = disparity.to(at_least_float32), occlusion.to(at_least_float32)
        confidence = F.interpolate(torch.cat(mass).view(n, 1, hs, ws), size=(h, w), mode="nearest")[:, 0]
        out: dict[str, Any] = {
            "disparity": disparity,
            "occlusion": occlusion,
            "disparity_low_res": disp_low_res,
            "confidence": confidence.clamp(0.0, 1.0),
            "sampled_rows": rows,
            "sampled_cols": cols,
        }
        if gt:
            out["gt_response"] = torch.cat(gt).view(n, hs, ws)
        if dust_l:
            out["gt_response_occ_left"] = torch.cat(dust_l)
        if dust_r:
            out["gt_response_occ_right"] = torch.cat(dust_r)
        return out

    def rows_per_chunk(self, width: int, budget_mb: float, fused: bool = False) -> int:
        """How many image rows fit the attention memory budget.

        Per row (left and right lines), float32: the optimal-transport temporaries ((W+1)^2, a
        few copies) and, on torch's operators, the logits and both relative-score tensors of one
        attention (heads x W x (2W-1) each) and the softmax; with the fused CPU kernel
        (``fused``) no heads x W x W map exists, only the projections (W x 4C per line), so
        fewer, larger chunks pay (docs/benchmarks.md, "STTR inference speed").
        """
        heads, channels = self.config.nheads, self.config.channel_dim
        attention = 2 * width * 4 * channels if fused else 2 * heads * width * (5 * width)
        per_row = 4 * (attention + 6 * (width + 1) ** 2)
        return max(1, int(budget_mb * 2**20 // per_row))
