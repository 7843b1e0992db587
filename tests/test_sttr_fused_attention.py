"""The compiled CPU attention kernel against torch's operators and the explicit formula."""
from __future__ import annotations

import copy
import os
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F

import endostereo.sttr as sttr
from endostereo.benchmarking import random_stereo_pair
from endostereo.sttr import fused_attention
from endostereo.sttr.attention import RelativeMultiheadAttention
from endostereo.sttr.position_encoding import relative_sine_table
from tests.float64_reference import PinnedBranches, assert_as_accurate, compared


def _cpu_flags() -> set[str]:
    line = next((row for row in open("/proc/cpuinfo") if row.startswith("flags")), "")
    return set(line.split()[2:])


CAN_BUILD = {"avx2", "fma"} <= _cpu_flags() and fused_attention.compiler() is not None


def test_kernel_builds_where_a_compiler_and_avx2_exist():
    # Every machine endostereo is developed and tested on has both; the kernel must then run.
    if not CAN_BUILD:
        pytest.skip("no C compiler or no AVX2/FMA here: attention runs on torch operators")
    assert fused_attention.available()


needs_kernel = pytest.mark.skipif(not CAN_BUILD, reason="no C compiler or no AVX2/FMA")


def _explicit_attention(q, k, v, k_r, q_r, heads, dtype=torch.float64):
    """softmax_j(q_i.k_j + q_i.k_r[W-1-i+j] + k_j.q_r[W-1-i+j]) v_j per head in ``dtype``
    (float64 by default; float32 for torch's operators as the float32 reference), with the
    W x W table of encodings gathered for every (i, j)."""
    b, w, e = q.shape
    d = e // heads
    split = lambda t: t.to(dtype).view(b, w, heads, d).transpose(1, 2)  # noqa: E731
    q, k, v = split(q), split(k), split(v)
    i, j = torch.arange(w)[:, None], torch.arange(w)[None]
    kr, qr = k_r.to(dtype)[:, w - 1 - i + j], q_r.to(dtype)[:, w - 1 - i + j]  # heads x W x W x d
    logits = (q @ k.transpose(-1, -2) + torch.einsum("bhid,hijd->bhij", q, kr)
              + torch.einsum("bhjd,hijd->bhij", k, qr))
    return (logits.softmax(-1) @ v).transpose(1, 2).reshape(b, w, e)


def test_the_avx512_build_exists_where_the_cpu_has_avx512():
    if not CAN_BUILD or "avx512f" not in _cpu_flags():
        pytest.skip("no AVX-512 here: only the 8-lane kernel runs")
    assert fused_attention.builds() == [8, 16]
    assert fused_attention.lanes_for(16) == 16 and fused_attention.lanes_for(8) == 8


def _skip_unless_built(lanes: int, head_dim: int) -> None:
    if lanes not in fused_attention.builds():
        pytest.skip(f"no {lanes}-lane kernel on this CPU")
    if head_dim % lanes:
        pytest.skip(f"the {lanes}-lane kernel takes heads of a multiple of {lanes} channels")


@needs_kernel
@pytest.mark.parametrize("lanes", [8, 16])
@pytest.mark.parametrize(("width", "heads", "head_dim"), [(1, 2, 8), (5, 8, 16), (8, 2, 8), (16, 2, 8), (17, 4, 16),
                                                          (33, 2, 16), (70, 2, 32), (131, 8, 16)])
def test_kernel_equals_the_explicit_attention(width, heads, head_dim, lanes):
    # Widths below, at and between the kernel's vectors, query blocks and key blocks.
    _skip_unless_built(lanes, head_dim)
    torch.manual_seed(width)
    b, e = 3, heads * head_dim
    q = torch.randn(b, width, e) * head_dim ** -0.5
    k, v = torch.randn(b, width, e), torch.randn(b, width, e)
    k_r, q_r = torch.randn(heads, 2 * width - 1, head_dim), torch.randn(heads, 2 * width - 1, head_dim) * 0.3
    with torch.no_grad():
        out = fused_attention.relative_attention(q, k, v, fused_attention.channel_major_table(k_r),
                                                 fused_attention.channel_major_table(q_r), heads, lanes=lanes)
    expected = _explicit_attention(q, k, v, k_r, q_r, heads)
    assert out.dtype == torch.float32 and out.shape == (b, width, e)
    assert (out.double() - expected).abs().max() < 2e-5


@needs_kernel
@pytest.mark.parametrize("width", [9, 64])
def test_attention_module_gives_the_same_values_with_and_without_the_kernel(width):
    # Self- and cross-attention, with the relative projections in both directions, as the
    # transformer calls them; the reference is torch's operators (banded products and SDPA).
    # Both against a float64 run: the kernel as accurate as torch's operators in float32.
    torch.manual_seed(0)
    attn = RelativeMultiheadAttention(32, 4).eval()
    left, right = torch.randn(6, width, 32), torch.randn(6, width, 32)
    table = relative_sine_table(width, 32, scale=3.0)
    results = []
    for module, dtype, enabled in ((attn, torch.float32, True), (attn, torch.float32, False),
                                   (copy.deepcopy(attn).double(), torch.float64, False)):
        with torch.no_grad(), fused_attention.enabled(enabled):
            rel = module.project_positions(table.to(dtype))
            assert (rel.k_r_t is not None) == enabled
            results.append({"self": module(left.to(dtype), rel=rel),
                            "cross": module(right.to(dtype), left.to(dtype), rel=rel.reversed())})
    assert_as_accurate(*results)


@needs_kernel
def test_kernel_stays_out_of_autograd_and_reduced_precision():
    attn = RelativeMultiheadAttention(16, 2)
    table = relative_sine_table(10, 16)
    assert attn.project_positions(table).k_r_t is None  # gradient enabled: no kernel tables
    with torch.no_grad():
        rel = attn.project_positions(table)
    assert rel.k_r_t is not None
    # bfloat16 autocast takes torch's operators, with or without a gradient (the kernel is float32 only).
    x = torch.randn(2, 10, 16, requires_grad=True)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert attn(x.detach(), rel=rel).dtype == torch.bfloat16
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not fused_attention.trainable(x, 8)
        assert attn(x, rel=attn.project_positions(table)).dtype == torch.bfloat16
    assert not fused_attention.usable(torch.zeros(1, dtype=torch.bfloat16), 8)
    assert not fused_attention.trainable(torch.zeros(1, dtype=torch.bfloat16), 8)
    # Heads wider than the backward kernel's registers train on torch's operators.
    assert fused_attention.trainable(x, fused_attention.MAX_TRAINING_HEAD_DIM)
    assert not fused_attention.trainable(x, fused_attention.MAX_TRAINING_HEAD_DIM + 8)


@needs_kernel
@pytest.mark.parametrize(("width", "heads", "head_dim"), [(1, 2, 8), (5, 8, 16), (17, 4, 16), (70, 2, 32),
                                                          (131, 8, 16), (40, 1, 64)])
def test_kernel_gradients_equal_those_of_the_explicit_attention(width, heads, head_dim):
    # Every input's gradient, the two tables' (summed over lines and threads) included, against
    # autograd through the float64 formula: as accurate as autograd through the float32 formula.
    # (At width 1 only v's gradient is not zero.)
    torch.manual_seed(width)
    b, e = 3, heads * head_dim
    inputs = (torch.randn(b, width, e) * head_dim ** -0.5, torch.randn(b, width, e), torch.randn(b, width, e),
              torch.randn(heads, 2 * width - 1, head_dim), torch.randn(heads, 2 * width - 1, head_dim) * 0.3)
    inputs = [t.requires_grad_() for t in inputs]
    grad_out = torch.randn(b, width, e)
    out = fused_attention.RelativeAttention.apply(*inputs, heads)
    grads = torch.autograd.grad(out, inputs, grad_out)
    inputs64 = [t.detach().double().requires_grad_() for t in inputs]
    expected = torch.autograd.grad(_explicit_attention(*inputs64, heads), inputs64, grad_out.double())
    plain = torch.autograd.grad(_explicit_attention(*inputs, heads, dtype=torch.float32), inputs, grad_out)
    names = ("q", "k", "v", "k_r", "q_r")
    for name, got, want in zip(names, grads, expected):
        assert got.dtype == torch.float32 and got.shape == want.shape, name
    assert_as_accurate(dict(zip(names, grads)), dict(zip(names, plain)), dict(zip(names, expected)))


@needs_kernel
@pytest.mark.parametrize("lanes", [8, 16])
@pytest.mark.parametrize(("width", "heads", "head_dim"), [(3, 2, 16), (37, 2, 16), (70, 1, 32)])
def test_each_build_recomputes_the_gradients_of_the_explicit_attention(width, heads, head_dim, lanes):
    # The backward pass recomputes the logits with the build's own forward kernel.
    _skip_unless_built(lanes, head_dim)
    torch.manual_seed(width)
    b, e = 2, heads * head_dim
    inputs = [torch.randn(b, width, e) * head_dim ** -0.5, torch.randn(b, width, e), torch.randn(b, width, e),
              torch.randn(heads, 2 * width - 1, head_dim), torch.randn(heads, 2 * width - 1, head_dim) * 0.3]
    grad_out = torch.randn(b, width, e)
    got = fused_attention.relative_attention_backward(*inputs, grad_out, heads, lanes=lanes)
    inputs64 = [t.double().requires_grad_() for t in inputs]
    expected = torch.autograd.grad(_explicit_attention(*inputs64, heads), inputs64, grad_out.double())
    inputs32 = [t.clone().requires_grad_() for t in inputs]
    plain = torch.autograd.grad(_explicit_attention(*inputs32, heads, dtype=torch.float32), inputs32, grad_out)
    names = ("q", "k", "v", "k_r", "q_r")
    assert_as_accurate(dict(zip(names, got)), dict(zip(names, plain)), dict(zip(names, expected)))


@needs_kernel
def test_kernel_gradients_for_column_blocks_of_one_projection_and_a_strided_gradient():
    # q, k, v as the attention passes them (column blocks of one projection's output, rows 3E
    # apart) and a gradient that arrives transposed.
    torch.manual_seed(7)
    b, width, heads, d = 2, 19, 2, 8
    e = heads * d
    qkv = torch.randn(b, width, 3 * e, requires_grad=True)
    tables = [torch.randn(heads, 2 * width - 1, d, requires_grad=True) for _ in range(2)]
    q, k, v = qkv.split(e, -1)
    grad_out = torch.randn(b, e, width).transpose(1, 2)
    leaves = [qkv, *tables]
    got = torch.autograd.grad(fused_attention.RelativeAttention.apply(q, k, v, *tables, heads), leaves, grad_out)
    plain = torch.autograd.grad(_explicit_attention(q, k, v, *tables, heads, dtype=torch.float32), leaves, grad_out)
    leaves64 = [t.detach().double().requires_grad_() for t in leaves]
    want = torch.autograd.grad(_explicit_attention(*leaves64[0].split(e, -1), *leaves64[1:], heads), leaves64,
                               grad_out.double())
    names = ("qkv", "k_r", "q_r")
    assert_as_accurate(dict(zip(names, got)), dict(zip(names, plain)), dict(zip(names, want)))


@needs_kernel
def test_kernel_gradient_refuses_a_second_derivative():
    x = [torch.randn(1, 5, 8, requires_grad=True) for _ in range(3)] + [torch.randn(1, 9, 8, requires_grad=True)] * 2
    grad = torch.autograd.grad(fused_attention.RelativeAttention.apply(*x, 1).sum(), x[0], create_graph=True)[0]
    with pytest.raises(RuntimeError):
        grad.sum().backward()


@needs_kernel
def test_checkpointed_layers_recompute_on_the_path_their_forward_took():
    # Forward with the kernel switched off, backward outside that context: the recomputation
    # must not switch to the kernel (it would save other tensors and fail).
    torch.manual_seed(5)
    net = sttr.build({"channel_dim": 16, "nheads": 2, "num_attn_layers": 2}).transformer.train()
    net.gradient_checkpointing = True
    left, right = torch.randn(3, 20, 16), torch.randn(3, 20, 16)
    table = relative_sine_table(20, 16, scale=3.0)

    def gradient(model, dtype, on):
        x = left.to(dtype).requires_grad_()
        rel = model.project_positions(table.to(dtype))
        with fused_attention.enabled(on):
            raw = model(x, right.to(dtype), rel)
        return {"left": torch.autograd.grad(raw.logsumexp(-1).sum(), x)[0]}

    # Against a float64 run, the kernel's gradient is as accurate as that of torch's operators.
    reference = gradient(copy.deepcopy(net).double(), torch.float64, False)
    assert_as_accurate(gradient(net, torch.float32, True), gradient(net, torch.float32, False), reference)


@needs_kernel
def test_training_attention_keeps_no_width_by_width_maps():
    # What autograd keeps for the backward pass: with the kernel, nothing of size W x W (the
    # reason a training step needs half the memory); on torch's operators, the bias and more.
    torch.manual_seed(3)
    attn = RelativeMultiheadAttention(32, 4).train()
    width = 24
    x = torch.randn(5, width, 32, requires_grad=True)
    table = relative_sine_table(width, 32, scale=3.0)
    for enabled in (True, False):
        shapes = []

        def keep(t):
            shapes.append(tuple(t.shape))
            return t

        with fused_attention.enabled(enabled), torch.autograd.graph.saved_tensors_hooks(keep, lambda t: t):
            attn(x, rel=attn.project_positions(table)).sum().backward()
        square = [s for s in shapes if len(s) >= 2 and s[-2:] == (width, width)]
        assert (not square) == enabled, shapes


@needs_kernel
def test_network_gradients_are_the_same_with_the_kernel_or_torch_operators(monkeypatch):
    # One training step's loss and every parameter's gradient, through the whole network, against
    # a float64 run of torch's operators (the kernel is float32 only). The kernel's error must be
    # of the size of the float32 torch operators' own: both round through Sinkhorn and the loss's
    # logarithms, by amounts that differ between CPUs.
    from endostereo.benchmarking import synthetic_training_batch
    from endostereo.sttr.losses import sttr_losses

    data = synthetic_training_batch((160, 128), 1, disparity_px=6, seed=2)
    torch.manual_seed(0)
    net = sttr.build({"channel_dim": 16, "nheads": 2, "num_attn_layers": 2}).train()
    branches = PinnedBranches(monkeypatch)
    calls = []
    real_apply = fused_attention.RelativeAttention.apply
    monkeypatch.setattr(fused_attention.RelativeAttention, "apply", lambda *a: calls.append(1) or real_apply(*a))

    def step(dtype, kernel):
        def run():
            model = copy.deepcopy(net).to(dtype)
            batch = {k: v.to(dtype) if v.is_floating_point() else v for k, v in data.items()}
            calls.clear()
            with fused_attention.enabled(kernel):
                out = model(batch["left"], batch["right"], stride=2, disp=batch["disp"], occ_mask=batch["occ_mask"],
                            occ_mask_right=batch["occ_mask_right"])
                loss = sttr_losses(out, batch["disp"], batch["occ_mask"])["aggregated"]
                loss.backward()
            assert bool(calls) == kernel  # the kernel ran exactly when switched on (never in float64)
            grads = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
            return {"loss": loss.detach()}, grads
        return run

    loss64, reference = branches.reference(step(torch.float64, kernel=False))
    loss_kernel, kernel = branches.replayed(step(torch.float32, kernel=True))
    loss_torch, plain = branches.replayed(step(torch.float32, kernel=False))
    assert_as_accurate(loss_kernel, loss_torch, loss64)
    assert kernel.keys() == plain.keys() == reference.keys()
    # Gradients that are zero but for rounding (biases right before a normalisation) are measured
    # on the scale of the whole gradient; all others on their own.
    own_scale = compared(reference)
    assert any("attn" in n for n in own_scale) and len(own_scale) > len(reference) // 2
    assert_as_accurate(kernel, plain, reference)


def test_heads_whose_dimension_the_kernel_cannot_take_run_on_torch_operators():
    # 8 channels over 2 heads: head dimension 4, not a multiple of the kernel's vectors.
    torch.manual_seed(2)
    attn = RelativeMultiheadAttention(8, 2).eval()
    x = torch.randn(3, 11, 8)
    with torch.no_grad():
        rel = attn.project_positions(relative_sine_table(11, 8))
        assert rel.k_r_t is None
        out = attn(x, rel=rel)
        e = 8
        w_q, w_k, w_v = attn.in_proj_weight.split(e)
        b_q, b_k, b_v = attn.in_proj_bias.split(e)
        expected = _explicit_attention(F.linear(x, w_q, b_q) * attn.scaling, F.linear(x, w_k, b_k),
                                       F.linear(x, w_v, b_v), rel.k_r, rel.q_r, 2)
        expected = attn.out_proj(expected.float())
    assert (out - expected).abs().max() < 1e-5


def test_channel_major_table_layout():
    table = torch.arange(2 * 7 * 8, dtype=torch.float32).view(2, 7, 8)  # heads x (2W-1) x d, W = 4
    out = fused_attention.channel_major_table(table)
    front = fused_attention.table_front(4)
    assert front == 28 and (front + 4 - 1) % 16 == 15  # row W - 1 at 15 mod 16
    assert out.shape == (2, 8, 96) and out.is_contiguous()  # T = 28 + 4 + 32 + 32 rounded up to 16
    assert out.data_ptr() % 64 == 0
    assert torch.equal(out[:, :, front:front + 7], table.transpose(1, 2))
    assert not out[:, :, :front].any() and not out[:, :, front + 7:].any()
    for width in range(1, 40):
        assert (fused_attention.table_front(width) + width - 1) % 16 == 15 and fused_attention.table_front(width) >= 16


@needs_kernel
def test_kernel_reads_strided_and_size_one_inputs_correctly():
    # Column blocks of one projection (as the attention passes them) and a width of 1, where
    # torch leaves any stride on the size-1 dimension.
    torch.manual_seed(4)
    for width in (1, 12):
        qkv = torch.randn(2, width, 3 * 16)
        q, k, v = qkv.split(16, -1)
        k_r, q_r = torch.randn(2, 2 * width - 1, 8), torch.randn(2, 2 * width - 1, 8)
        odd = torch.randn(2, width, 16).as_strided((2, width, 16), (16 * width, 5 if width == 1 else 16, 1))
        with torch.no_grad():
            out = fused_attention.relative_attention(odd, k, v, fused_attention.channel_major_table(k_r),
                                                     fused_attention.channel_major_table(q_r), 2, scale=0.5)
        expected = _explicit_attention(odd * 0.5, k, v, k_r, q_r, 2)
        assert (out.double() - expected).abs().max() < 2e-5


@needs_kernel
def test_kernel_rejects_what_it_cannot_compute():
    q = torch.randn(1, 4, 12)
    tables = fused_attention.channel_major_table(torch.randn(3, 7, 4))  # d = 4
    with pytest.raises(ValueError, match="multiple of 8"):
        fused_attention.relative_attention(q, q, q, tables, tables, heads=3)
    q = torch.randn(1, 4, 16)
    wrong = fused_attention.channel_major_table(torch.randn(2, 41, 8))  # a table for W = 21
    assert fused_attention.table_length(21) != fused_attention.table_length(4)
    with pytest.raises(ValueError, match="channel_major_table of 7 rows"):
        fused_attention.relative_attention(q, q, q, wrong, wrong, heads=2)
    tables = fused_attention.channel_major_table(torch.randn(2, 7, 8))
    with pytest.raises(ValueError, match="float32 CPU tensors"):
        fused_attention.relative_attention(q, q, q, tables.bfloat16(), tables, heads=2)


@needs_kernel
def test_network_output_is_the_same_with_the_kernel_or_torch_operators(monkeypatch):
    # Disparity and occlusion against a float64 run of torch's operators: the kernel's error is
    # of the size of the float32 torch operators' own, winner-take-all near-ties pinned.
    from endostereo.sttr.predict import normalise

    torch.manual_seed(0)
    net = sttr.build({"channel_dim": 16, "nheads": 2, "num_attn_layers": 2}).eval()
    left, right = random_stereo_pair((160, 128), seed=1, shift_px=6)
    branches = PinnedBranches(monkeypatch, relu=False)

    def reference():
        cpu = torch.device("cpu")
        with torch.no_grad():
            out = copy.deepcopy(net).double()(normalise(left, cpu).double(), normalise(right, cpu).double(), stride=2)
        return {"disparity": out["disparity"][0], "occlusion": out["occlusion"][0]}

    def predicted(kernel):
        def run():
            with fused_attention.enabled(kernel):
                pred = sttr.predict(net, left, right, stride=2)
            return {"disparity": torch.from_numpy(pred.disparity_px), "occlusion": torch.from_numpy(pred.occlusion_prob)}
        return run

    expected = branches.reference(reference)
    assert_as_accurate(branches.replayed(predicted(True)), branches.replayed(predicted(False)), expected,
                       ["disparity", "occlusion"])


@needs_kernel
def test_kernel_is_compiled_into_the_cache_and_can_be_switched_off(tmp_path):
    code = ("from endostereo.sttr import fused_attention as f; import sys; "
            "print(f.available(), sorted(p.name for p in f.cache_dir().glob('*.so')))")
    env = {**os.environ, "ENDOSTEREO_CACHE": str(tmp_path)}
    built = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert built.stdout.startswith("True") and "fused_attention-" in built.stdout
    off = subprocess.run([sys.executable, "-c", code], env={**env, fused_attention.DISABLE_ENV: "0"},
                         capture_output=True, text=True, check=True)
    assert off.stdout.startswith("False")
    narrow = subprocess.run([sys.executable, "-c", "from endostereo.sttr import fused_attention as f; print(f.builds())"],
                            env={**env, fused_attention.DISABLE_ENV: "avx2"}, capture_output=True, text=True, check=True)
    assert narrow.stdout.strip() == "[8]"


def test_torch_path_matches_sdpa_reference_without_kernel():
    # The operators the kernel replaces, on their own: the fallback stays exact.
    torch.manual_seed(1)
    attn = RelativeMultiheadAttention(16, 2).eval()
    x = torch.randn(2, 12, 16)
    with torch.no_grad(), fused_attention.enabled(False):
        rel = attn.project_positions(relative_sine_table(12, 16))
        out = attn(x, rel=rel)
        e = 16
        w_q, w_k, w_v = attn.in_proj_weight.split(e)
        b_q, b_k, b_v = attn.in_proj_bias.split(e)
        q = F.linear(x, w_q, b_q) * attn.scaling
        expected = _explicit_attention(q, F.linear(x, w_k, b_k), F.linear(x, w_v, b_v),
                                       rel.k_r, rel.q_r, 2)
        expected = attn.out_proj(expected.float())
    assert (out - expected).abs().max() < 1e-5
