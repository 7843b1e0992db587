"""STTR's parts on their own: attention mask, relative terms, optimal transport, the 3 px
window, stride sampling, checkpoints and input errors."""
from __future__ import annotations

import copy
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import endostereo.sttr as sttr
from endostereo.errors import InputError
from endostereo.sttr.attention import RelativeMultiheadAttention, banded_relative
from endostereo.sttr.context_adjustment import cat_channels
from endostereo.sttr.position_encoding import relative_sine_table
from endostereo.sttr.predict import bfloat16_is_fast
from endostereo.sttr.regression import optimal_transport, windowed_disparity
from tests.float64_reference import EPS32, PinnedBranches, assert_as_accurate

SMALL = {"channel_dim": 16, "num_attn_layers": 1, "nheads": 2, "cal_num_blocks": 1, "cal_feat_dim": 4,
         "cal_expansion_ratio": 2}


@pytest.mark.parametrize("block", [1, 2, 3, 5, 64])
def test_banded_relative_picks_the_diagonals(block):
    # Against the diagonals gathered in float64, within the float32 error bound of a sum of d
    # products (and the 1 it accumulates onto): at most (d + 1) eps of the sum of their magnitudes.
    torch.manual_seed(4)
    h, b, w, d = 2, 3, 5, 4
    x, table = torch.randn(h, b, w, d), torch.randn(h, 2 * w - 1, d)
    out = banded_relative(x, table, block=block)
    a, j = torch.arange(w)[:, None], torch.arange(w)[None]
    rows = table.double()[:, w - 1 - a + j]  # h x W x W x d: row W-1-a+j for query a, key j
    expected = torch.einsum("hbad,hajd->hbaj", x.double(), rows)
    magnitude = torch.einsum("hbad,hajd->hbaj", x.double().abs(), rows.abs())
    assert ((out.double() - expected).abs() <= d * EPS32 * magnitude).all()
    acc = torch.ones(h, b, w, w)
    summed = banded_relative(x, table, block=block, out=acc, accumulate=True)
    assert ((summed.double() - (expected + 1)).abs() <= (d + 1) * EPS32 * (magnitude + 1)).all()
    transposed = torch.empty(h, b, w, w)
    banded_relative(x, table, block=block, out=transposed.transpose(-1, -2))
    assert torch.equal(transposed, out.transpose(-1, -2))


def test_relative_attention_equals_explicit_w_by_w_encoding():
    """The table-and-gather formulation equals encoding every (i, j) pair explicitly."""
    torch.manual_seed(0)
    w, e, heads = 7, 8, 2
    attn = RelativeMultiheadAttention(e, heads)
    q_in, k_in = torch.randn(3, w, e), torch.randn(3, w, e)
    table = relative_sine_table(w, e, scale=2.0)
    logits = attn(q_in, k_in, rel=attn.project_positions(table), logits_only=True)
    w_q, w_k, _ = attn.in_proj_weight.split(e)
    b_q, b_k, _ = attn.in_proj_bias.split(e)
    d = e // heads
    q = (q_in @ w_q.T + b_q) * d ** -0.5
    k = k_in @ w_k.T + b_k
    expected = torch.zeros(3, w, w)
    for i in range(w):
        for j in range(w):
            pos = table[w - 1 - i + j]  # encodes i - j
            q_r, k_r = (pos @ w_q.T + b_q) * d ** -0.5, pos @ w_k.T + b_k
            for h in range(heads):
                s = slice(h * d, (h + 1) * d)
                expected[:, i, j] += (q[:, i, s] * k[:, j, s]).sum(-1) + (q[:, i, s] * k_r[s]).sum(-1) \
                    + (q_r[s] * k[:, j, s]).sum(-1)
    assert torch.allclose(logits, expected, atol=1e-4)


def test_position_table_encodes_query_minus_key_distance():
    table = relative_sine_table(4, 6, scale=3.0)
    assert table.shape == (7, 6)
    # Row m encodes distance (W - 1 - m) * scale: row 3 is distance 0 -> sin 0, cos 0.
    assert torch.allclose(table[3], torch.tensor([0.0, 1.0, 0.0, 1.0, 0.0, 1.0]))
    assert torch.isclose(table[0, 0], torch.sin(torch.tensor(9.0)))


def test_last_cross_attention_mask_forbids_right_beyond_left():
    attn = RelativeMultiheadAttention(8, 2)
    x = torch.randn(2, 6, 8)
    logits = attn(x, torch.randn(2, 6, 8), causal=True, logits_only=True)
    i, j = torch.meshgrid(torch.arange(6), torch.arange(6), indexing="ij")
    assert torch.isneginf(logits[:, j > i]).all()
    assert torch.isfinite(logits[:, j <= i]).all()


def test_sinkhorn_marginals():
    torch.manual_seed(1)
    w = 9
    plan = optimal_transport(torch.randn(2, w, w) * 3, torch.tensor(0.3), iterations=10)
    # Scaled by 2W: the last update normalises rows, so each real row sums to exactly 1 and the
    # dustbin row to W; columns are close to their marginals after 10 iterations.
    assert torch.allclose(plan[:, :w].sum(-1), torch.ones(2, w), atol=1e-5)
    assert torch.allclose(plan[:, w].sum(-1), torch.full((2,), float(w)), atol=1e-4)
    assert torch.allclose(plan[:, :, :w].sum(-2), torch.ones(2, w), atol=0.05)
    assert (plan >= 0).all()


def test_sinkhorn_product_form_equals_log_space_and_falls_back_per_line():
    # Inference runs the iterations on the product form; against the log-space iterations in
    # float64 it is as accurate as they are in float32. Line 1's scores span 2000 nats: its
    # scalings leave the float32 range, so that line alone is recomputed in log space.
    from endostereo.sttr import regression

    torch.manual_seed(5)
    w = 40
    attn = torch.randn(3, w, w) * 8
    attn[1] *= 250
    attn[2, :, 30:] = float("-inf")  # masked keys, as the last causal layer has
    phi = torch.tensor(0.4)
    marginal = torch.cat([torch.ones(w), torch.tensor([float(w)])]) / (2 * w)
    scores = regression._with_dustbins(attn, phi)
    _, ok = regression._sinkhorn_scaled(scores.clone(), marginal, 10)
    assert ok.tolist() == [True, False, True]
    with torch.no_grad():
        got = optimal_transport(attn, phi)
    log32 = regression._sinkhorn_log(scores, marginal, 10)
    log64 = regression._sinkhorn_log(scores.double(), marginal.double(), 10)
    assert torch.isfinite(got).all() and not got[2, :w, 30:w].any()
    assert_as_accurate({"plan": got}, {"plan": log32}, {"plan": log64})


def test_sinkhorn_records_its_gradient_in_log_space(monkeypatch):
    # The product form writes over its kernel in place: with a gradient it must never run.
    from endostereo.sttr import regression

    def refuse(*args):
        raise AssertionError("the product form ran while a gradient was recorded")

    monkeypatch.setattr(regression, "_sinkhorn_scaled", refuse)
    torch.manual_seed(6)
    attn = (torch.randn(2, 7, 7) * 3).requires_grad_()
    phi = torch.tensor(0.3, requires_grad=True)
    plan = optimal_transport(attn, phi)
    plan[:, :7, :7].square().sum().backward()
    assert attn.grad is not None and torch.isfinite(attn.grad).all() and phi.grad is not None


def test_window_at_the_image_border():
    w = 5
    match = torch.zeros(1, w, w)
    match[0, 0, 0] = 0.6   # best match at the left border: window (-1, 0, 1)
    match[0, 0, 1] = 0.2
    match[0, 4, 4] = 0.5   # best match at the right border: window (3, 4, 5)
    match[0, 4, 3] = 0.5
    match[0, 2, 0] = 0.05  # window mass below 0.1: not renormalised, occlusion 0
    disp, occ, mass = windowed_disparity(match)
    # Row 0: shifts (0 - j) clipped at 0 are all 0.
    assert disp[0, 0] == 0.0 and occ[0, 0] == pytest.approx(1 - 0.8)
    # Row 4: j = 3 (shift 1) and 4 (shift 0) equally weighted; the outside neighbour weighs 0.
    assert disp[0, 4] == pytest.approx(0.5) and occ[0, 4] == pytest.approx(0.0)
    assert disp[0, 2] == pytest.approx(0.05 * 2) and occ[0, 2] == 0.0 and mass[0, 2] == pytest.approx(0.05)


@pytest.mark.parametrize("stride,h,w", [(3, 128, 160), (2, 131, 173), (1, 128, 136), (4, 130, 170)])
def test_stride_sampling(stride, h, w):
    model = sttr.build(SMALL)
    rows, cols = model.sampled_indices(h, w, stride)
    assert rows[0] == stride // 2 and cols[0] == stride // 2
    assert torch.all(torch.diff(cols) == stride) and cols[-1] < w and cols[-1] + stride >= w
    model.eval()
    with torch.no_grad():
        out = model(torch.randn(1, 3, h, w), torch.randn(1, 3, h, w), stride=stride)
    assert out["disparity_low_res"].shape == (1, len(rows), len(cols))
    assert out["disparity"].shape == (1, h, w) and out["occlusion"].shape == (1, h, w)


def test_light_variant_fixed_stride_and_quarter_resolution():
    model = sttr.build({**SMALL, "variant": "light"}).eval()
    with torch.no_grad():
        out = model(torch.randn(1, 3, 130, 170), torch.randn(1, 3, 130, 170), stride=None)
    assert out["disparity_low_res"].shape == (1, 33, 43)
    with pytest.raises(ValueError, match="fixed stride"):
        model(torch.randn(1, 3, 130, 170), torch.randn(1, 3, 130, 170), stride=3)


def test_row_chunks_do_not_change_the_result(monkeypatch):
    # One row per chunk against all rows at once, both against a float64 run of all rows at
    # once: as accurate as each other, winner-take-all near-ties pinned.
    torch.manual_seed(2)
    model = sttr.build(SMALL).eval()
    left, right = torch.randn(1, 3, 128, 144), torch.randn(1, 3, 128, 144)
    branches = PinnedBranches(monkeypatch, relu=False)

    def disparity(net, dtype, row_budget_mb):
        def run():
            with torch.no_grad():
                return {"disparity": net(left.to(dtype), right.to(dtype), stride=2, row_budget_mb=row_budget_mb)["disparity"]}
        return run

    reference = branches.reference(disparity(copy.deepcopy(model).double(), torch.float64, 1e6))
    whole = branches.replayed(disparity(model, torch.float32, 1e6))
    chunked = branches.replayed(disparity(model, torch.float32, 0.001))
    assert model.rows_per_chunk(72, 0.001) == 1
    assert_as_accurate(chunked, whole, reference, ["disparity"])


def test_endostereo_checkpoint_round_trip(tmp_path):
    model = sttr.build({**SMALL, "regression_head": "softmax"})
    with torch.no_grad():
        model.regression_head.phi.fill_(0.7)
    path = sttr.save(model, tmp_path / "m.pt", meta={"steps": 5})
    loaded = sttr.load(path)
    assert loaded.config == model.config and not loaded.training
    assert loaded.regression_head.phi.item() == pytest.approx(0.7)


def test_checkpoint_errors_name_the_keys(tmp_path):
    state = sttr.build(SMALL).state_dict()
    state.pop("regression_head.phi")
    state["extra.weight"] = torch.zeros(1)
    path = tmp_path / "bad.pth"
    torch.save({"state_dict": state}, path)
    with pytest.raises(InputError, match=r"missing keys: regression_head\.phi.*unexpected keys: extra\.weight"):
        sttr.load(path, config={"nheads": 2})
    with pytest.raises(InputError, match="does not exist"):
        sttr.load(tmp_path / "nope.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot read"):
        sttr.load(tmp_path / "junk.pth")


def test_predict_checks_its_input():
    model = sttr.build(SMALL).eval()
    img = np.zeros((128, 160, 3), np.uint8)
    with pytest.raises(InputError, match="differ in size"):
        sttr.predict(model, img, np.zeros((128, 161, 3), np.uint8))
    with pytest.raises(InputError, match="H x W x 3"):
        sttr.predict(model, img, np.zeros((128, 160), np.uint8))
    with pytest.raises(InputError, match="at least 128 px"):
        sttr.predict(model, np.zeros((127, 160, 3), np.uint8), np.zeros((127, 160, 3), np.uint8))
    bad = np.zeros((128, 160, 3), np.float32)
    bad[3, 4, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        sttr.predict(model, bad, bad)
    with pytest.raises(InputError, match="mode"):
        sttr.predict(model, img, img, mode="turbo")


@pytest.mark.parametrize("capabilities, warnings_expected", [({"amx_bf16": True}, 0), ({"avx2": True}, 1)])
def test_predict_returns_disparity_occlusion_confidence_in_both_modes(monkeypatch, capabilities, warnings_expected):
    # 'fast' warns that it is slower where bfloat16 is emulated (no AMX-BF16 / AVX512-BF16 units),
    # and with bfloat16 units where exact mode has the fused float32 attention kernel.
    from endostereo.sttr import fused_attention

    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: capabilities)
    torch.manual_seed(3)
    model = sttr.build(SMALL).eval()
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (128, 160, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    exact = sttr.predict(model, left, right, stride=2, mode="exact")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fast = sttr.predict(model, left, right, stride=2, mode="fast")
    slow_warnings = [w for w in caught if "slower than 'exact'" in str(w.message)]
    assert len(slow_warnings) == warnings_expected
    kernel_warnings = [w for w in caught if "fused float32 kernel" in str(w.message)]
    assert len(kernel_warnings) == (1 - warnings_expected) * fused_attention.available()
    for p in (exact, fast):
        assert p.disparity_px.shape == (128, 160) and p.disparity_px.dtype == np.float32
        assert np.isfinite(p.disparity_px).all()
        assert ((p.occlusion_prob >= 0) & (p.occlusion_prob <= 1)).all()
        assert ((p.confidence >= 0) & (p.confidence <= 1)).all()


def _cpuinfo_flags() -> set[str]:
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.exists():
        pytest.skip("no /proc/cpuinfo to check the bfloat16 query against (not Linux)")
    line = next((ln for ln in cpuinfo.read_text().splitlines() if ln.startswith("flags")), "")
    return set(line.split(":", 1)[-1].split())


def test_bfloat16_is_fast_agrees_with_the_cpu_flags():
    flags = _cpuinfo_flags()
    assert bfloat16_is_fast(torch.device("cpu")) == bool({"amx_bf16", "avx512_bf16"} & flags)


def test_fast_mode_warns_on_a_cpu_where_exact_is_faster():
    from endostereo.sttr import fused_attention
    from endostereo.sttr.predict import precision_context

    cpu = torch.device("cpu")
    if bfloat16_is_fast(cpu) and not fused_attention.available():
        pytest.skip("bfloat16 units and no fused kernel: the one CPU case where fast mode may pay")
    reason = "no bfloat16 matrix units" if not bfloat16_is_fast(cpu) else "fused float32 kernel"
    with pytest.warns(RuntimeWarning, match=reason):
        precision_context("fast", cpu)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        precision_context("exact", cpu)


def test_keep_freed_memory_is_idempotent():
    from endostereo.sttr.runtime import keep_freed_memory

    first = keep_freed_memory()
    assert keep_freed_memory() == first
    import sys
    if sys.platform.startswith("linux"):
        assert first is True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator settings")
def test_training_keeps_freed_full_resolution_maps_in_the_process():
    # A 200 MB tensor freed and allocated again: under the inference setting it comes back from
    # the kernel as fresh pages (one fault per 4 KB page touched); once training has run, glibc
    # hands the freed block back without a single fault.
    code = """
import resource, sys, torch
from endostereo.sttr.runtime import keep_freed_memory
assert keep_freed_memory(training=sys.argv[1] == 'training')
def faults_of_reuse():
    torch.ones(50 << 20)  # 200 MB, freed at once
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.ones(50 << 20)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
faults_of_reuse()
print(faults_of_reuse())
"""
    faults = {}
    for setting in ("inference", "training"):
        run = subprocess.run([sys.executable, "-c", code, setting], capture_output=True, text=True, check=True)
        faults[setting] = int(run.stdout.split()[-1])
    assert faults["inference"] >= 100  # 200 MB: 51,200 pages of 4 KB, or 100 huge pages of 2 MB
    assert faults["training"] < faults["inference"] / 10


def test_cat_channels_equals_cat_channels_last_at_inference_nchw_with_a_gradient():
    torch.manual_seed(1)
    a, b = torch.randn(2, 1, 9, 11), torch.randn(2, 5, 9, 11).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        out = cat_channels([a, b])
    assert torch.equal(out, torch.cat([a, b], dim=1)) and out.is_contiguous(memory_format=torch.channels_last)
    out = cat_channels([a, b.requires_grad_()])
    assert torch.equal(out, torch.cat([a, b], dim=1)) and out.is_contiguous()
    out.sum().backward()
    assert torch.equal(b.grad, torch.ones_like(b))


def test_double_conv_consume_equals_forward_and_takes_the_input():
    from endostereo.sttr.feature_extractor import DoubleConv

    # Both against the forward in float64: consume as accurate as the forward in float32.
    torch.manual_seed(2)
    block = DoubleConv(5, 4)
    x = torch.randn(2, 5, 9, 10)
    holder = [x.clone()]
    with torch.no_grad():
        out = block.consume(holder)
        assert holder == []
        assert_as_accurate({"x": out}, {"x": block(x)}, {"x": copy.deepcopy(block).double()(x.double())})


def test_a_direct_forward_applies_the_allocator_settings_once():
    # predict() is not the only way in: a direct call of the module gets the same process settings.
    import subprocess
    import sys

    # A forward with a gradient recorded (training) raises the setting to the training one.
    code = ("import torch, endostereo.sttr as sttr, endostereo.sttr.runtime as rt\n"
            f"net = sttr.build({SMALL!r}).eval()\n"
            "x = torch.randn(1, 3, 128, 160)\n"
            "seen = [rt.applied_mmap_threshold_bytes()]\n"
            "with torch.no_grad(): net(x, x, stride=2)\n"
            "seen.append(rt.applied_mmap_threshold_bytes())\n"
            "net(x, x, stride=2)\n"
            "seen.append(rt.applied_mmap_threshold_bytes())\n"
            "print(*seen)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    from endostereo.sttr.runtime import MMAP_THRESHOLD_BYTES, TRAINING_MMAP_THRESHOLD_BYTES
    assert out == ["0", str(MMAP_THRESHOLD_BYTES), str(TRAINING_MMAP_THRESHOLD_BYTES)]


def test_projection_on_onednn_equals_linear():
    # Inference rows through oneDNN's 1 x 1 convolution, against F.linear in float64; with a
    # gradient it is F.linear itself.
    from endostereo.sttr.runtime import ONEDNN_MIN_ROWS, project

    torch.manual_seed(3)
    x = torch.randn(3, ONEDNN_MIN_ROWS, 24)[:, ::2]  # rows of a strided view
    weight, bias = torch.randn(40, 24), torch.randn(40)
    with torch.no_grad():
        got = project(x, weight, bias)
    expected = torch.nn.functional.linear(x.double(), weight.double(), bias.double())
    plain = torch.nn.functional.linear(x, weight, bias)
    assert got.shape == (3, ONEDNN_MIN_ROWS // 2, 40) and got.dtype == torch.float32
    assert_as_accurate({"y": got}, {"y": plain}, {"y": expected})
    assert torch.equal(project(x, weight.requires_grad_(), bias), plain)
