"""Normalisation and weight-normalised convolution as the published STTR uses them."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class BatchStatNorm2d(nn.Module):
    """Batch normalisation that always uses the statistics of the current batch.

    The published STTR disables running statistics, so training and inference both normalise
    with the mean and (biased) variance of the batch, which at inference is the left and right
    image stacked together. ``num_batches_tracked`` is kept only so that published state dicts
    load strictly; it is never updated or used.

    Shapes: x is N x C x H x W; output the same.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.num_features = num_features
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long))

    def forward(self, x: Tensor) -> Tensor:
        return F.batch_norm(x, None, None, self.weight, self.bias, training=True, momentum=0.0, eps=self.eps)

    def forward_(self, x: Tensor) -> Tensor:
        """The same, written over ``x`` (inference only). For the full-resolution maps this is a
        quarter of the time (no fresh 336 MB to fault in at 640 x 512) and one map less in
        memory; the values are identical (tested against :meth:`forward`)."""
        if torch.is_grad_enabled() and x.requires_grad:
            raise RuntimeError("forward_ overwrites its input: use forward while recording a gradient")
        dense = x.is_contiguous() or x.is_contiguous(memory_format=torch.channels_last)
        if x.dtype != self.weight.dtype or not dense:  # autocast's mixed dtypes; strided views
            return x.copy_(self.forward(x))
        stats = x.new_empty(2, self.num_features)
        torch.ops.aten.native_batch_norm.out(x, self.weight, self.bias, None, None, True, 0.0, self.eps,
                                             out=x, save_mean=stats[0], save_invstd=stats[1])
        return x

    def extra_repr(self) -> str:
        return f"{self.num_features}, eps={self.eps}"


class WeightNormConv2d(nn.Module):
    """3 x 3 (or any) convolution with weight normalisation ``w = g * v / ||v||``.

    The norm runs over every dimension but the output channel, as ``torch.nn.utils.weight_norm``
    with ``dim=0``; parameters are named ``weight_g`` (C_out x 1 x 1 x 1) and ``weight_v``
    (C_out x C_in x k x k) to match the published checkpoints.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, padding: int = 1) -> None:
        super().__init__()
        v = torch.empty(out_channels, in_channels, kernel_size, kernel_size)
        nn.init.kaiming_uniform_(v, a=5 ** 0.5)
        self.weight_v = nn.Parameter(v)
        self.weight_g = nn.Parameter(v.flatten(1).norm(dim=1).view(-1, 1, 1, 1).clone())
        self.bias = nn.Parameter(torch.zeros(out_channels))
        self.padding = padding

    @property
    def weight(self) -> Tensor:
        v = self.weight_v
        return v * (self.weight_g / v.flatten(1).norm(dim=1).view(-1, 1, 1, 1))

    def forward(self, x: Tensor) -> Tensor:
        return F.conv2d(x, self.weight, self.bias, padding=self.padding)
