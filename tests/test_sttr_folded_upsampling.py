"""The full-resolution step at inference: the folded up-sampling, the in-place second convolution
and normalisation, against what they replace."""
from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

import endostereo.sttr as sttr
from endostereo.sttr.feature_extractor import conv3x3_in_place
from endostereo.sttr.folded_upsampling import folded_upsample_conv, phase_kernels
from endostereo.sttr.norm import BatchStatNorm2d
from tests.float64_reference import assert_as_accurate


def _unfolded(x, images, w_t, b_t, w_conv):
    """What the published network computes: transposed convolution, centre crop, concatenation
    with the image, zero-padded 3 x 3 convolution."""
    up = F.conv_transpose2d(x, w_t, b_t, stride=2)
    h, w = images.shape[-2:]
    top, left = (up.shape[-2] - h) // 2, (up.shape[-1] - w) // 2
    return F.conv2d(torch.cat([up[..., top:top + h, left:left + w], images], 1), w_conv, padding=1)


@pytest.mark.parametrize(("n", "m", "height", "width"), [
    (8, 9, 16, 18),   # crop offset 0 in both directions
    (8, 9, 17, 19),   # output as large as the transposed convolution's
    (9, 10, 15, 16),  # offsets 2 and 2
    (65, 66, 128, 130),  # STTR's 4x step at 130 x 128: offsets 1 and 1
    (7, 7, 11, 12),   # offsets 2 and 1
])
def test_folded_step_equals_transposed_convolution_then_convolution(n, m, height, width):
    torch.manual_seed(n * m)
    c = 6
    x = torch.randn(2, c, n, m, dtype=torch.float64)
    images = torch.randn(2, 3, height, width, dtype=torch.float64)
    w_t, b_t = torch.randn(c, c, 3, 3, dtype=torch.float64), torch.randn(c, dtype=torch.float64)
    w_conv = torch.randn(5, c + 3, 3, 3, dtype=torch.float64)
    expected = _unfolded(x, images, w_t, b_t, w_conv)
    out = folded_upsample_conv(x, images, w_t, b_t, w_conv, memory_format=torch.contiguous_format)
    assert out.shape == expected.shape
    # borders included: the ring correction is what makes the first and last rows and columns right
    assert (out - expected).abs().max() < 1e-9 * expected.abs().max()


def test_phase_kernels_have_two_or_three_taps_per_direction():
    kernels = phase_kernels(torch.randn(4, 3, 3, 3), torch.randn(3, 3, 3, 3))
    assert {k: tuple(v.shape[-2:]) for k, v in kernels.items()} == {
        (0, 0): (2, 2), (0, 1): (2, 3), (1, 0): (3, 2), (1, 1): (3, 3)}
    # 25 taps per 2 x 2 outputs instead of the 9 + 36 of the two convolutions
    assert sum(v.shape[-1] * v.shape[-2] for v in kernels.values()) == 25


def test_folded_step_rejects_an_image_larger_than_the_upsampled_features():
    with pytest.raises(ValueError, match="do not up-sample to an image of 20 x 18"):
        folded_upsample_conv(torch.randn(1, 2, 8, 8), torch.randn(1, 3, 20, 18), torch.randn(2, 2, 3, 3),
                             torch.randn(2), torch.randn(2, 5, 3, 3))


def test_tokenizer_gives_the_same_features_at_inference_and_in_training():
    # Inference takes the folded path, a recorded gradient the published one.
    # Both against the published path in float64: the folded one as accurate as the published one.
    torch.manual_seed(0)
    net = sttr.build({"channel_dim": 16, "nheads": 2, "num_attn_layers": 1})
    images = torch.randn(2, 3, 130, 141)
    features = net.backbone(images)
    with torch.no_grad():
        folded = net.tokenizer([f.detach() for f in features], images)
    plain = net.tokenizer(features, images)
    assert plain.requires_grad and folded.shape == plain.shape == (2, 16, 130, 141)
    reference = copy.deepcopy(net.tokenizer).double()([f.detach().double() for f in features], images.double())
    assert reference.requires_grad  # the published path
    assert_as_accurate({"x": folded}, {"x": plain.detach()}, {"x": reference.detach()})


def test_tokenizer_builds_the_folded_kernels_once_per_state_of_the_weights():
    torch.manual_seed(1)
    net = sttr.build({"channel_dim": 16, "nheads": 2, "num_attn_layers": 1})
    images = torch.randn(2, 3, 130, 141)
    features = [f.detach() for f in net.backbone(images)]
    with torch.no_grad():
        net.tokenizer(features, images)
        first = net.tokenizer._folded_kernels
        net.tokenizer(features, images)
        assert net.tokenizer._folded_kernels is first  # reused
        net.tokenizer.dense_block[2].double_conv[0].weight.mul_(1.5)  # as an optimiser step changes it
        folded = net.tokenizer(features, images)
        assert net.tokenizer._folded_kernels is not first
    plain = net.tokenizer(features, images)  # the published path, with the changed weight
    reference = copy.deepcopy(net.tokenizer).double()([f.double() for f in features], images.double())
    assert_as_accurate({"x": folded}, {"x": plain.detach()}, {"x": reference.detach()})


@pytest.mark.parametrize(("height", "strip_rows", "fmt"), [(5, 64, torch.channels_last), (65, 64, torch.channels_last),
                                                         (130, 64, torch.contiguous_format), (9, 2, torch.channels_last),
                                                         (7, 1, torch.channels_last)])
def test_conv3x3_in_place_equals_the_convolution(height, strip_rows, fmt):
    # Both against the convolution in float64: in place as accurate as torch's convolution.
    torch.manual_seed(height)
    conv = torch.nn.Conv2d(6, 6, 3, padding=1, bias=False)
    x = torch.randn(2, 6, height, 13).contiguous(memory_format=fmt)
    with torch.no_grad():
        expected = conv(x)
        out = conv3x3_in_place(conv, x.clone(memory_format=fmt), strip_rows=strip_rows)
        reference = F.conv2d(x.double(), conv.weight.double(), padding=1)
    assert out.shape == expected.shape
    assert_as_accurate({"x": out}, {"x": expected}, {"x": reference})


def test_conv3x3_in_place_refuses_other_convolutions():
    with pytest.raises(ValueError, match="bias-free 3 x 3"):
        conv3x3_in_place(torch.nn.Conv2d(4, 4, 3, padding=1), torch.zeros(1, 4, 8, 8))
    with pytest.raises(ValueError, match="equal channels"):
        conv3x3_in_place(torch.nn.Conv2d(4, 5, 3, padding=1, bias=False), torch.zeros(1, 4, 8, 8))


def test_batch_norm_in_place_equals_batch_norm_and_refuses_a_gradient():
    torch.manual_seed(3)
    norm = BatchStatNorm2d(5)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5)
        norm.bias.normal_()
    # Each against the normalisation in float64: in place as accurate as the module's forward.
    norm64 = copy.deepcopy(norm).double()
    x = (torch.randn(2, 5, 9, 11) * 3 + 1).contiguous(memory_format=torch.channels_last)
    expected, reference = norm(x), norm64(x.double())
    with torch.no_grad():
        target = x.clone(memory_format=torch.channels_last)
        out = norm.forward_(target)
    assert out.data_ptr() == target.data_ptr()
    assert_as_accurate({"x": out}, {"x": expected.detach()}, {"x": reference.detach()})
    for other in (x.contiguous(), torch.randn(2, 5, 9, 22)[..., ::2]):  # NCHW, and a strided view
        expected, reference = norm(other), norm64(other.double())
        with torch.no_grad():
            out = norm.forward_(other)
        assert out.data_ptr() == other.data_ptr()
        assert_as_accurate({"x": out}, {"x": expected.detach()}, {"x": reference.detach()})
    with pytest.raises(RuntimeError, match="overwrites its input"):
        norm.forward_(torch.zeros(1, 5, 2, 2, requires_grad=True))
