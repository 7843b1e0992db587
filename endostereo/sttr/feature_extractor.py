"""Hourglass feature extractor (paper Sec. 3.1, Fig. A1).

Contracting path (:class:`SppBackbone`): three convolutions to 1/2, residual blocks to 1/4 and 1/8,
spatial pyramid pooling to 1/16. Expanding path (:class:`Tokenizer`): transposed convolutions and
dense blocks back to 1/4, then (STTR) a 4x transposed-convolution step and a double convolution
with the image to full resolution. STTR-light stops at 1/4.

Module and parameter names follow the published checkpoints key for key.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from endostereo.sttr import winograd
from endostereo.sttr.folded_upsampling import folded_upsample_conv, phase_kernels, winograd_phase_weight
from endostereo.sttr.norm import BatchStatNorm2d
from endostereo.sttr.runtime import activation_format, parameter_state

#: Channels of the backbone outputs at 1/4, 1/8 and 1/16 resolution.
BACKBONE_CHANNELS = (64, 128, 128)


def _conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, kernel_size=3, stride=stride, padding=1, bias=False)


class ResidualBlock(nn.Module):
    """ResNet basic block: two 3x3 conv-BN, identity (or 1x1 conv-BN projection) shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = _conv3x3(c_in, c_out, stride)
        self.bn1 = BatchStatNorm2d(c_out)
        self.conv2 = _conv3x3(c_out, c_out)
        self.bn2 = BatchStatNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, kernel_size=1, stride=stride, bias=False), BatchStatNorm2d(c_out)
            )

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + identity, inplace=True)


def _residual_stage(c_in: int, c_out: int, blocks: int, stride: int) -> nn.Sequential:
    layers = [ResidualBlock(c_in, c_out, stride)]
    layers += [ResidualBlock(c_out, c_out) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


def _spp_branch(pool: int) -> nn.Sequential:
    return nn.Sequential(
        nn.AvgPool2d((pool, pool), stride=(pool, pool)),
        nn.Conv2d(128, 32, kernel_size=1, bias=False),
        BatchStatNorm2d(32),
        nn.ReLU(inplace=True),
    )


class SppBackbone(nn.Module):
    """Contracting path. Input 2N x 3 x H x W (left and right stacked), H, W >= 128.

    Returns ``[f4, f8, f16]``: 2N x 64 x H/4 x W/4, 2N x 128 x H/8 x W/8 and the pyramid
    pooling features 2N x 128 x H/16 x W/16 (sizes rounded up).
    """

    def __init__(self) -> None:
        super().__init__()
        self.in_conv = nn.Sequential(
            nn.Conv2d(3, 16, kernel_size=3, padding=1, stride=2, bias=False), BatchStatNorm2d(16), nn.ReLU(inplace=True),
            _conv3x3(16, 16), BatchStatNorm2d(16), nn.ReLU(inplace=True),
            _conv3x3(16, 32), BatchStatNorm2d(32), nn.ReLU(inplace=True),
        )
        self.resblock_1 = _residual_stage(32, 64, 3, 2)
        self.resblock_2 = _residual_stage(64, 128, 3, 2)
        self.branch1 = _spp_branch(16)
        self.branch2 = _spp_branch(8)
        self.branch3 = _spp_branch(4)
        self.branch4 = _spp_branch(2)

    def forward(self, images: Tensor) -> list[Tensor]:
        h, w = images.shape[-2:]
        f4 = self.resblock_1(self.in_conv(images))
        f8 = self.resblock_2(f4)
        size16 = (math.ceil(h / 16), math.ceil(w / 16))
        pyramid = [
            F.interpolate(branch(f8), size=size16, mode="bilinear", align_corners=False)
            for branch in (self.branch1, self.branch2, self.branch3, self.branch4)
        ]
        return [f4, f8, torch.cat(pyramid, dim=1)]


class DenseLayer(nn.Module):
    """DenseNet layer: BN-ReLU-1x1 conv to ``bn_size * growth`` channels, BN-ReLU-3x3 conv to ``growth``."""

    def __init__(self, c_in: int, growth_rate: int, bn_size: int = 4) -> None:
        super().__init__()
        self.norm1 = BatchStatNorm2d(c_in)
        self.conv1 = nn.Conv2d(c_in, bn_size * growth_rate, kernel_size=1, bias=False)
        self.norm2 = BatchStatNorm2d(bn_size * growth_rate)
        self.conv2 = nn.Conv2d(bn_size * growth_rate, growth_rate, kernel_size=3, padding=1, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        x = self.conv1(F.relu(self.norm1(x)))
        return self.conv2(F.relu(self.norm2(x), inplace=True))


class DenseBlock(nn.Module):
    """``num_layers`` dense layers; each sees the input and every earlier layer's output.

    Returns the concatenation ``[input, new_1, ..., new_L]`` along channels.
    """

    def __init__(self, num_layers: int, c_in: int, growth_rate: int) -> None:
        super().__init__()
        for i in range(num_layers):
            self.add_module(f"denselayer{i + 1}", DenseLayer(c_in + i * growth_rate, growth_rate))

    def forward(self, x: Tensor) -> Tensor:
        features = [x]
        for layer in self.children():
            features.append(layer(torch.cat(features, dim=1)))
        return torch.cat(features, dim=1)


def _center_crop(x: Tensor, height: int, width: int) -> Tensor:
    top = (x.shape[-2] - height) // 2
    left = (x.shape[-1] - width) // 2
    return x[..., top:top + height, left:left + width]


class TransitionUp(nn.Module):
    """2x (or 4x) up-sampling by transposed convolution, centre-cropped to the skip features and
    concatenated with them: output channels = ``c_out + skip channels``."""

    def __init__(self, c_in: int, c_out: int, scale: int = 2) -> None:
        super().__init__()
        if scale == 2:
            self.convTrans = nn.ConvTranspose2d(c_in, c_out, kernel_size=3, stride=2, padding=0, bias=True)
        elif scale == 4:
            # No ReLU between the two transposed convolutions, as published.
            self.convTrans = nn.Sequential(
                nn.ConvTranspose2d(c_in, c_out, kernel_size=3, stride=2, padding=0, bias=False),
                BatchStatNorm2d(c_out),
                nn.ConvTranspose2d(c_out, c_out, kernel_size=3, stride=2, padding=0, bias=True),
            )
        else:
            raise ValueError(f"scale must be 2 or 4, got {scale}")

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        up = _center_crop(self.convTrans(x), skip.shape[-2], skip.shape[-1])
        return torch.cat([up, skip], dim=1)


class DoubleConv(nn.Module):
    """Two 3x3 conv-BN-ReLU (the full-resolution step of the expanding path)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.double_conv = nn.Sequential(
            _conv3x3(c_in, c_out), BatchStatNorm2d(c_out), nn.ReLU(inplace=True),
            _conv3x3(c_out, c_out), BatchStatNorm2d(c_out), nn.ReLU(inplace=True),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.double_conv(x)

    def consume(self, holder: list[Tensor]) -> Tensor:
        """The same for the one input in ``holder``, which is taken out of it and freed after the
        first convolution. At full resolution this halves the peak memory: two full-size tensors
        are alive at any time instead of four (a caller's reference would keep the input alive
        to the end)."""
        x = holder.pop()
        conv1, norm1, relu1, conv2, norm2, relu2 = self.double_conv
        y = conv1(x)
        del x
        y = relu1(norm1(y))
        z = conv2(y)
        del y
        return relu2(norm2(z))


#: Output rows per strip of :func:`conv3x3_in_place`.
IN_PLACE_STRIP_ROWS = 64


def conv3x3_in_place(conv: nn.Conv2d, x: Tensor, strip_rows: int = IN_PLACE_STRIP_ROWS) -> Tensor:
    """``conv(x)`` for a bias-free 3 x 3 convolution with stride 1 and padding 1 and as many
    output as input channels, written over ``x`` strip by strip (inference): the output needs
    no second map of x's size, only a strip's worth.

    Each strip of output rows [a, b) reads input rows a-1 ... b; row b-1 is kept before the
    strip is written, because the next strip still reads it.
    """
    if conv.kernel_size != (3, 3) or conv.stride != (1, 1) or conv.padding != (1, 1) or conv.bias is not None \
            or conv.in_channels != conv.out_channels or conv.groups != 1 or conv.dilation != (1, 1) \
            or conv.padding_mode != "zeros":
        raise ValueError(f"conv3x3_in_place needs a bias-free 3 x 3, stride 1, padding 1 convolution "
                         f"with equal channels, got {conv}")
    n, c, h, w = x.shape
    fmt = torch.channels_last if x.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format
    zero_row = x.new_zeros(n, c, 1, w).contiguous(memory_format=fmt)
    above = zero_row
    for a in range(0, h, strip_rows):
        b = min(a + strip_rows, h)
        below = x[:, :, b:b + 1] if b < h else zero_row
        strip = torch.cat([above, x[:, :, a:b], below], dim=2).contiguous(memory_format=fmt)
        out = F.conv2d(strip, conv.weight, padding=(0, 1))
        above = x[:, :, b - 1:b].clone(memory_format=fmt)
        x[:, :, a:b] = out
    return x


def _sampled(x: Tensor, sample: tuple[int, int] | None) -> Tensor:
    """Rows and columns first, first + stride, ... of ``x`` (a view), or x for None."""
    if sample is None:
        return x
    first, stride = sample
    return x[:, :, first::stride, first::stride]


class Tokenizer(nn.Module):
    """Expanding path from 1/16 back to full resolution (STTR) or 1/4 (STTR-light).

    Args:
        channel_dim: output feature channels C.
        full_resolution: STTR (True) ends with a 4x step and a double convolution with the image;
            STTR-light (False) ends at 1/4 resolution.
        growth_rate: dense-block growth (published: 4 for STTR, 16 for STTR-light).
        block_layers: layers per dense block (published: 4).
    """

    def __init__(self, channel_dim: int, full_resolution: bool, growth_rate: int, block_layers: int = 4) -> None:
        super().__init__()
        c4, c8, c16 = BACKBONE_CHANNELS
        new = growth_rate * block_layers
        self.new_channels = new
        self.channel_dim = channel_dim
        self.full_resolution = full_resolution
        self.bottle_neck = DenseBlock(block_layers, c16, growth_rate)
        up = [TransitionUp(new, new), TransitionUp(new, new)]
        dense = [DenseBlock(block_layers, new + c8, growth_rate), DenseBlock(block_layers, new + c4, growth_rate)]
        if full_resolution:
            up.append(TransitionUp(new, channel_dim, scale=4))
            dense.append(DoubleConv(channel_dim + 3, channel_dim))
        self.up = nn.ModuleList(up)
        self.dense_block = nn.ModuleList(dense)

    def forward(self, features: list[Tensor], images: Tensor | None = None,
                sample: tuple[int, int] | None = None) -> Tensor:
        """features: ``[f4, f8, f16]`` from :class:`SppBackbone`; images: 2N x 3 x H x W (STTR only).

        Returns 2N x C x H x W (STTR) or 2N x C x H/4 x W/4 (STTR-light). ``sample`` (first,
        stride), STTR only: just the rows and columns first, first + stride, ... of the
        full-resolution output (what the transformer reads); where the Winograd path runs
        (:mod:`endostereo.sttr.winograd`) the last normalisation then runs on those alone, with
        the statistics of the whole map.
        """
        f4, f8, f16 = features
        out = self.bottle_neck(f16)[:, -self.new_channels:]
        out = self.dense_block[0](self.up[0](out, f8))[:, -self.new_channels:]
        out = self.dense_block[1](self.up[1](out, f4))
        if not self.full_resolution:
            # STTR-light keeps the last channel_dim channels of the dense block's output, which
            # include some of its input channels when channel_dim exceeds the new channels.
            return out[:, -self.channel_dim:]
        out = out[:, -self.new_channels:]
        if images is None:
            raise ValueError("the full-resolution tokenizer needs the input images")
        # PyTorch's CPU transposed convolution is the slow part the fold removes; on CUDA it was
        # never measured, so the published computation runs there.
        if not torch.is_grad_enabled() and images.device.type == "cpu":
            return self._full_resolution_folded(out, images, sample)
        full = [self.up[2](out, images)]
        del out
        return _sampled(self.dense_block[2].consume(full), sample)

    def _phase_kernels(self, conv_t: nn.ConvTranspose2d, conv: nn.Conv2d) -> tuple[dict, Tensor]:
        """The fold's kernels (:func:`phase_kernels`) and their Winograd transform
        (:func:`winograd_phase_weight`), built once per state of the weights: an optimiser step
        or ``load_state_dict`` changes a parameter's version or storage, and then they are built
        again."""
        stamp = parameter_state(conv_t.weight, conv.weight)
        cached = getattr(self, "_folded_kernels", None)
        if cached is None or cached[0] != stamp:
            kernels = phase_kernels(conv.weight[:, :conv_t.weight.shape[1]], conv_t.weight)
            cached = (stamp, kernels, winograd_phase_weight(kernels))
            self._folded_kernels = cached
        return cached[1], cached[2]

    def _full_resolution_folded(self, out: Tensor, images: Tensor, sample: tuple[int, int] | None = None) -> Tensor:
        """The 4x step and the double convolution with the last transposed convolution folded
        into the first convolution (:mod:`endostereo.sttr.folded_upsampling`): the same values
        at inference, without the full-resolution transposed convolution."""
        conv_t1, norm, conv_t2 = self.up[2].convTrans
        conv1, norm1, _, conv2, norm2, _ = self.dense_block[2].double_conv
        if conv1.bias is not None:
            raise ValueError("the folded full-resolution step expects the published bias-free first convolution")
        x = norm(conv_t1(out))
        del out
        kernels, winograd_weight = self._phase_kernels(conv_t2, conv1)
        y = folded_upsample_conv(x, images, conv_t2.weight, conv_t2.bias, conv1.weight,
                                 memory_format=activation_format(), kernels=kernels, winograd_weight=winograd_weight)
        del x
        # One full-resolution map alive from here on: normalisation and the second convolution
        # write over it.
        if conv2.bias is None and winograd.usable(y, conv2.weight.shape[0]) and conv2.weight.shape[1] == y.shape[1]:
            # The first normalisation and its ReLU are applied as the convolution reads its input,
            # the second only where the transformer reads (both with the whole map's statistics):
            # two passes over the map instead of six.
            affine = winograd.batch_norm_affine(y, norm1.weight, norm1.bias, norm1.eps)
            y = winograd.conv3x3_(y, winograd.cached_weight(conv2), input_affine=affine)
            if sample is None:
                return norm2.forward_(y).relu_()
            scale, shift = winograd.batch_norm_affine(y, norm2.weight, norm2.bias, norm2.eps)
            kept = _sampled(y, sample)
            return (kept * scale.view(1, -1, 1, 1) + shift.view(1, -1, 1, 1)).relu_()
        y = norm1.forward_(y).relu_()
        y = conv3x3_in_place(conv2, y)
        return _sampled(norm2.forward_(y).relu_(), sample)
