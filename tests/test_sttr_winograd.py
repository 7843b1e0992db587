"""The Winograd F(4 x 4, 3 x 3) convolution of STTR's full-resolution step, against float64
convolutions."""
from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

import endostereo.sttr as sttr
from endostereo.sttr import kernel_build, winograd
from endostereo.sttr.folded_upsampling import folded_upsample_conv, phase_kernels, winograd_phase_weight
from tests.float64_reference import EPS32, assert_as_accurate

CL = torch.channels_last
CAN_BUILD = {"avx2", "fma"} <= kernel_build._cpu_flags() and kernel_build.compiler() is not None
needs_kernel = pytest.mark.skipif(not CAN_BUILD, reason="no C compiler or no AVX2/FMA")

#: B^T and A^T as winograd.c writes them out, for the interpolation points 0, 1, -1, 1/2, -2, inf.
BT = torch.tensor([[1, -1.5, -2, 1.5, 1, 0], [0, -1, 0.5, 2.5, 1, 0], [0, 1, -2.5, 0.5, 1, 0],
                   [0, -2, -1, 2, 1, 0], [0, 0.5, -1, -0.5, 1, 0], [0, 1, -1.5, -2, 1.5, 1]], dtype=torch.float64)
AT = torch.tensor([[1, 1, 1, 1, 1, 0], [0, 1, -1, 0.5, -2, 0], [0, 1, 1, 0.25, 4, 0], [0, 1, -1, 0.125, -8, 1]],
                  dtype=torch.float64)


def _tiles(x, h, w):
    """x: N x C x H x W float64 -> its 6 x 6 input blocks, N x C x TR x TC x 6 x 6 (zero padded)."""
    tr, tc = (h + 3) // 4, (w + 3) // 4
    return F.pad(x, (1, tc * 4 + 1 - w, 1, tr * 4 + 1 - h)).unfold(2, 6, 4).unfold(3, 6, 4)


def _rounding_scale(x, weight):
    """|A^T| [sum_c |G| |g| |G^T| * |B^T| |d| |B|] |A| per output, N x C_out x H x W: what the
    float32 rounding of every transform and product is proportional to (each term's size)."""
    n, c, h, w = x.shape
    g = winograd.G.abs()
    u = torch.einsum("ak,oikl,bl->oiab", g, weight.double().abs(), g)
    v = torch.einsum("ai,nctwij,bj->nctwab", BT.abs(), _tiles(x.double().abs(), h, w), BT.abs())
    m = torch.einsum("nctwab,ocab->notwab", v, u)
    y = torch.einsum("ia,notwab,jb->notwij", AT.abs(), m, AT.abs())
    return y.permute(0, 1, 2, 4, 3, 5).reshape(n, -1, y.shape[2] * 4, y.shape[3] * 4)[:, :, :h, :w]


def test_the_transform_matrices_compute_a_convolution_exactly_in_float64():
    # The three matrices of winograd.c and winograd.py belong together: in float64 the algorithm
    # is exact up to float64 rounding.
    torch.manual_seed(0)
    x, weight = torch.randn(2, 5, 9, 11, dtype=torch.float64), torch.randn(3, 5, 3, 3, dtype=torch.float64)
    n, c, h, w = x.shape
    u = winograd.transformed_weight(weight).reshape(6, 6, 5, 3)
    v = torch.einsum("ai,nctwij,bj->nctwab", BT, _tiles(x, h, w), BT)
    y = torch.einsum("ia,notwab,jb->notwij", AT, torch.einsum("nctwab,abco->notwab", v, u), AT)
    y = y.permute(0, 1, 2, 4, 3, 5).reshape(n, 3, -1, y.shape[3] * 4)[:, :, :h, :w]
    expected = F.conv2d(x, weight, padding=1)
    assert (y - expected).abs().max() < 1e-12 * expected.abs().max()


@needs_kernel
@pytest.mark.parametrize(("n", "c_in", "c_out", "h", "w", "strip_rows"), [
    (1, 128, 128, 37, 50, 8),  # STTR's channels; a height and width not a multiple of 4
    (2, 17, 64, 21, 30, 8),    # input channels not a multiple of the lanes
    (1, 64, 16, 19, 13, 4),
    (2, 4, 8, 9, 9, 16),       # 8 output channels: the 8-lane build, one strip
    (1, 16, 16, 5, 3, 4),      # smaller than one block in width
])
def test_winograd_convolution_is_a_convolution_within_its_rounding(n, c_in, c_out, h, w, strip_rows):
    torch.manual_seed(c_in * h)
    x = torch.randn(n, c_in, h, w).contiguous(memory_format=CL)
    weight, bias = torch.randn(c_out, c_in, 3, 3) * 0.1, torch.randn(c_out)
    u = winograd.transformed_weight(weight)
    expected = F.conv2d(x.double(), weight.double(), bias.double(), padding=1)
    scale = _rounding_scale(x, weight) + bias.double().abs().view(1, -1, 1, 1)
    with torch.no_grad():
        y = winograd.conv3x3(x, u, bias, strip_rows=strip_rows)
        relu = winograd.conv3x3(x, u, bias, relu=True, strip_rows=strip_rows)
        base = torch.randn(n, c_out, h, w).contiguous(memory_format=CL)
        added = winograd.conv3x3(x, u, bias, add_to=base.clone(memory_format=CL), strip_rows=strip_rows)
        direct = F.conv2d(x, weight, bias, padding=1)
    assert y.is_contiguous(memory_format=CL) and y.shape == expected.shape
    # Every operation rounds once, by at most EPS32 of a term no larger than its share of the
    # scale: C_in products and sums plus the 24 of the four transforms bound the total.
    bound = (c_in + 24) * EPS32 * scale
    assert ((y.double() - expected).abs() <= bound).all()
    assert ((relu.double() - expected.clamp(min=0)).abs() <= bound).all()
    assert ((added.double() - expected - base.double()).abs() <= bound + EPS32 * base.double().abs()).all()
    assert_as_accurate({"y": y}, {"y": direct}, {"y": expected})


@needs_kernel
@pytest.mark.parametrize("c_out", [128, 24, 8])
def test_both_builds_compute_the_same_convolution(c_out):
    # 128: full blocks of 6 x 4 (16 lanes) and 6 x 2 (8 lanes) output vectors; 24 and 8: the
    # narrower blocks at the end of a row.
    builds = [w for w in (8, 16) if kernel_build.winograd_library(w) is not None and c_out % w == 0]
    torch.manual_seed(c_out)
    x = torch.randn(2, 32, 13, 23).contiguous(memory_format=CL)
    weight = torch.randn(c_out, 32, 3, 3) * 0.1
    expected = F.conv2d(x.double(), weight.double(), padding=1)
    bound = (32 + 24) * EPS32 * _rounding_scale(x, weight)
    u = winograd.transformed_weight(weight)
    for width in builds:
        with torch.no_grad():
            y = winograd.conv3x3(x, u, strip_rows=8, vector_lanes=width)
        assert ((y.double() - expected).abs() <= bound).all(), width
    assert builds


@needs_kernel
@pytest.mark.parametrize(("n", "h", "strip_rows"), [(1, 37, 8), (2, 32, 16), (1, 16, 4)])
def test_in_place_convolution_keeps_the_rows_the_next_strip_reads(n, h, strip_rows):
    # One image too: its last row of a strip must be copied before the strip is written over,
    # even where a row of one image is already a contiguous tensor.
    torch.manual_seed(h)
    x = torch.randn(n, 32, h, 21).contiguous(memory_format=CL)
    weight = torch.randn(32, 32, 3, 3) * 0.1
    expected = F.conv2d(x.double(), weight.double(), padding=1)
    with torch.no_grad():
        out = winograd.conv3x3_(x.clone(memory_format=CL), winograd.transformed_weight(weight), strip_rows=strip_rows)
    assert ((out.double() - expected).abs() <= (32 + 24) * EPS32 * _rounding_scale(x, weight)).all()


@needs_kernel
@pytest.mark.parametrize(("n", "m", "height", "width", "runs"), [
    (65, 66, 128, 130, True),   # STTR's 4x step at 130 x 128: offsets 1 and 1
    (9, 10, 15, 16, True),      # offsets 2 and 2
    (8, 9, 17, 19, False),      # a phase reads beyond the last row: the direct phases run
])
def test_phases_by_winograd_equal_the_direct_phases(n, m, height, width, runs, monkeypatch):
    torch.manual_seed(n)
    c = winograd.MIN_CHANNELS
    x = torch.randn(2, c, n, m).contiguous(memory_format=CL)
    images = torch.randn(2, 3, height, width)
    w_t, b_t, w_conv = torch.randn(c, c, 3, 3) * 0.2, torch.randn(c), torch.randn(8, c + 3, 3, 3) * 0.2
    kernels = phase_kernels(w_conv[:, :c], w_t)
    u = winograd_phase_weight(kernels)
    reference = folded_upsample_conv(x.double(), images.double(), w_t.double(), b_t.double(), w_conv.double(),
                                     memory_format=torch.contiguous_format)
    with torch.no_grad():
        direct = folded_upsample_conv(x, images, w_t, b_t, w_conv, kernels=kernels)
        calls = []
        original = winograd.run
        monkeypatch.setattr(winograd, "run", lambda *a, **k: (calls.append(1), original(*a, **k))[1])
        fast = folded_upsample_conv(x, images, w_t, b_t, w_conv, kernels=kernels, winograd_weight=u)
    assert bool(calls) == runs
    assert fast.is_contiguous(memory_format=CL)
    assert_as_accurate({"y": fast}, {"y": direct}, {"y": reference})


def test_winograd_stays_off_where_it_does_not_run():
    x = torch.randn(1, winograd.MIN_CHANNELS, 8, 8).contiguous(memory_format=CL)
    with torch.no_grad():
        assert winograd.usable(x, 16) == CAN_BUILD
        assert not winograd.usable(x[:, :winograd.MIN_CHANNELS - 8].contiguous(memory_format=CL), 16)  # too few
        assert not winograd.usable(x, 12)  # output channels not a multiple of 8
        assert not winograd.usable(x.contiguous(), 16)  # NCHW
        assert not winograd.usable(x.double(), 16)
    assert not winograd.usable(x, 16)  # a gradient is recorded
    x = x[:, :16].contiguous(memory_format=CL)
    with pytest.raises(ValueError, match="multiple of 4"):
        winograd.conv3x3(x, winograd.transformed_weight(torch.randn(16, 16, 3, 3)), strip_rows=6)
    with pytest.raises(ValueError, match="36 x C_in x C_out"):
        winograd.conv3x3(x, torch.randn(36, 8, 16))


def test_kernel_builds_where_a_compiler_and_avx2_exist():
    if not CAN_BUILD:
        pytest.skip("no C compiler or no AVX2/FMA here: convolutions run on oneDNN's direct algorithm")
    assert kernel_build.winograd_library(8) is not None
    if "avx512f" in kernel_build._cpu_flags():
        assert winograd.lanes(128) == 16


@needs_kernel
def test_phases_with_output_channels_no_build_writes_run_directly(monkeypatch):
    # 68 output channels (not a multiple of 8): the direct phases, not an error.
    torch.manual_seed(3)
    c, c1 = winograd.MIN_CHANNELS, 68
    x = torch.randn(2, c, 9, 10).contiguous(memory_format=CL)
    images = torch.randn(2, 3, 15, 16)
    w_t, b_t, w_conv = torch.randn(c, c, 3, 3) * 0.1, torch.randn(c), torch.randn(c1, c + 3, 3, 3) * 0.1
    kernels = phase_kernels(w_conv[:, :c], w_t)
    monkeypatch.setattr(winograd, "run", lambda *a, **k: pytest.fail("Winograd ran on 68 output channels"))
    reference = folded_upsample_conv(x.double(), images.double(), w_t.double(), b_t.double(), w_conv.double(),
                                     memory_format=torch.contiguous_format)
    with torch.no_grad():
        out = folded_upsample_conv(x, images, w_t, b_t, w_conv, kernels=kernels,
                                   winograd_weight=winograd_phase_weight(kernels))
    assert (out.double() - reference).abs().max() < 1e-4 * reference.abs().max()


@needs_kernel
def test_run_refuses_what_the_c_code_cannot_take():
    x = torch.randn(1, 16, 8, 8).contiguous(memory_format=CL)
    u = winograd.transformed_weight(torch.randn(16, 16, 3, 3))
    with torch.no_grad():
        with pytest.raises(ValueError, match="bias must be 16"):
            winograd.conv3x3(x, u, bias=torch.zeros(1))
        with pytest.raises(ValueError, match="shares its input's memory"):
            winograd.run(x, u, [winograd._whole(x)])
        if kernel_build.winograd_library(16) is not None:
            # 24 product channels: the 16-lane products would leave the last 8 unwritten
            with pytest.raises(ValueError, match="multiple of the build's lanes"):
                winograd.run(x, winograd.transformed_weight(torch.randn(24, 16, 3, 3)),
                             [winograd._whole(torch.empty(1, 16, 8, 8, memory_format=CL))], vector_lanes=16)


@needs_kernel
def test_a_destination_that_would_write_outside_its_map_is_refused():
    x = torch.randn(1, 8, 8, 8).contiguous(memory_format=CL)
    u = winograd.transformed_weight(torch.randn(8, 8, 3, 3))
    y = torch.empty(1, 8, 8, 8, memory_format=CL)
    outside = winograd.Destination(y, 0, 8, -8, (512, 64, 8), (0, 8), (0, 8))  # column -1 of row 0
    with torch.no_grad(), pytest.raises(ValueError, match="writes outside"):
        winograd.run(x, u, [outside])


@needs_kernel
@pytest.mark.parametrize("sample", [None, (1, 3), (0, 2)])
def test_tokenizer_with_winograd_gives_the_published_features(sample):
    # 128 channels: the phases and the second convolution by Winograd, the first normalisation
    # folded into that convolution's input, the second (with a sample) run where it is read.
    torch.manual_seed(2)
    net = sttr.build({"channel_dim": winograd.MIN_CHANNELS, "nheads": 8, "num_attn_layers": 1})
    images = torch.randn(2, 3, 130, 141).contiguous(memory_format=CL)
    features = [f.detach() for f in net.backbone(images)]
    with torch.no_grad():
        fast = net.tokenizer(features, images, sample=sample)
        conv2 = net.tokenizer.dense_block[2].double_conv[3]
        assert winograd.usable(torch.empty(1, 128, 4, 4).contiguous(memory_format=CL), 128)
        assert getattr(conv2, "_winograd_weight", None) is not None  # the Winograd path ran
    plain = net.tokenizer(features, images, sample=sample)  # recording a gradient: the published path
    reference = copy.deepcopy(net.tokenizer).double()([f.double() for f in features], images.double(), sample=sample)
    assert fast.shape == plain.shape
    assert_as_accurate({"x": fast}, {"x": plain.detach()}, {"x": reference.detach()})
