"""STTR's training-time paths: the relative bias's own gradient, the memory layout under
autograd, and the training-step benchmark's batch."""
from __future__ import annotations

import copy

import pytest
import torch

import endostereo.sttr as sttr
from endostereo.sttr import fused_attention
from endostereo.benchmarking import bench_sttr_train_step, synthetic_training_batch
from endostereo.sttr.attention import RELATIVE_BLOCK, RelativeBias, RelativeMultiheadAttention, relative_bias
from endostereo.sttr.losses import sttr_losses
from endostereo.sttr.position_encoding import relative_sine_table
from endostereo.sttr.runtime import activation_format
from tests.float64_reference import PinnedBranches, assert_as_accurate

SMALL = {"channel_dim": 16, "num_attn_layers": 2, "nheads": 2, "cal_num_blocks": 1, "cal_feat_dim": 4,
         "cal_expansion_ratio": 2}


def _explicit_bias(q, k, k_r, q_r_flipped):
    """Both relative terms by gathering a W x W table of encodings for every (i, j)."""
    w = q.shape[2]
    i, j = torch.arange(w)[:, None], torch.arange(w)[None]
    return (torch.einsum("hbid,hijd->hbij", q, k_r[:, w - 1 - i + j])
            + torch.einsum("hbjd,hijd->hbij", k, q_r_flipped[:, w - 1 - j + i]))


@pytest.mark.parametrize("width", [5, RELATIVE_BLOCK + 7, 2 * RELATIVE_BLOCK + 3])
def test_relative_bias_value_and_gradient_equal_the_explicit_terms(width):
    # float32 runs in blocks of RELATIVE_BLOCK query positions: one, two and three blocks here.
    torch.manual_seed(width)
    h, b, d = 2, 3, 4
    q, k = torch.randn(h, b, width, d, requires_grad=True), torch.randn(h, b, width, d, requires_grad=True)
    k_r, q_r = torch.randn(h, 2 * width - 1, d, requires_grad=True), torch.randn(h, 2 * width - 1, d, requires_grad=True)
    inputs = (q, k, k_r, q_r)
    grad_out = torch.randn(h, b, width, width)
    out = RelativeBias.apply(*inputs)
    grads = torch.autograd.grad(out, inputs, grad_out)
    as64 = [t.detach().double().requires_grad_() for t in inputs]
    expected = _explicit_bias(*as64)
    expected_grads = torch.autograd.grad(expected, as64, grad_out.double())
    # Against the explicit terms in float64: as accurate as the explicit terms in float32.
    plain = _explicit_bias(*inputs)
    plain_grads = torch.autograd.grad(plain, inputs, grad_out)
    assert_as_accurate({"bias": out}, {"bias": plain}, {"bias": expected})
    with torch.no_grad():
        assert torch.equal(relative_bias(*inputs), out)  # the inference path: same values, no graph
    names = ("q", "k", "k_r", "q_r")
    assert_as_accurate(dict(zip(names, grads)), dict(zip(names, plain_grads)), dict(zip(names, expected_grads)))


def test_relative_bias_passes_gradcheck_on_transposed_inputs():
    torch.manual_seed(3)
    h, b, w, d = 2, 2, 6, 3
    # q and k as the attention passes them: heads-first views of batch-first tensors.
    q = torch.randn(b, h, w, d, dtype=torch.float64).transpose(0, 1).requires_grad_()
    k = torch.randn(b, h, w, d, dtype=torch.float64).transpose(0, 1).requires_grad_()
    k_r = torch.randn(h, 2 * w - 1, d, dtype=torch.float64, requires_grad=True)
    q_r = torch.randn(h, 2 * w - 1, d, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(RelativeBias.apply, (q, k, k_r, q_r))


def test_attention_gradients_equal_with_and_without_recording_the_relative_bias():
    # The summed logits of the last layer take the in-place path without a gradient and the
    # autograd function with one; values agree, and the gradient matches finite differences.
    torch.manual_seed(0)
    w, e, heads = 9, 8, 2
    attn = RelativeMultiheadAttention(e, heads).double()
    q_in, k_in = torch.randn(3, w, e, dtype=torch.float64), torch.randn(3, w, e, dtype=torch.float64)
    table = relative_sine_table(w, e, scale=2.0).double()
    with torch.no_grad():
        plain = attn(q_in, k_in, rel=attn.project_positions(table), logits_only=True)
    recorded = attn(q_in, k_in, rel=attn.project_positions(table), logits_only=True)
    assert recorded.requires_grad and torch.allclose(recorded, plain)
    values = lambda x: attn(x, k_in, rel=attn.project_positions(table))  # noqa: E731
    assert torch.autograd.gradcheck(values, (q_in.clone().requires_grad_(),))
    # The last layer's summed, causal logits (the raw attention optimal transport works on).
    raw = lambda x, y: attn(x, y, rel=attn.project_positions(table), causal=True, logits_only=True)  # noqa: E731
    # -inf above the diagonal has no finite difference: check the allowed entries.
    allowed = lambda x, y: raw(x, y).masked_select(torch.ones(w, w, dtype=torch.bool).tril())  # noqa: E731
    assert torch.autograd.gradcheck(allowed, (q_in.clone().requires_grad_(), k_in.clone().requires_grad_()))


def test_activation_format_is_channels_last_only_without_a_gradient():
    assert activation_format() == torch.contiguous_format
    with torch.no_grad():
        assert activation_format() == torch.channels_last
    with torch.inference_mode():
        assert activation_format() == torch.channels_last


def test_synthetic_training_batch_is_consistent():
    batch = synthetic_training_batch((64, 32), 2, disparity_px=5)
    left, right, disp = batch["left"], batch["right"], batch["disp"]
    assert left.shape == (2, 3, 32, 64) and disp.shape == (2, 32, 64)
    # Right pixel x - d shows what left pixel x shows, wherever that is inside the right image.
    assert torch.equal(right[..., 10 - 5], left[..., 10])
    assert bool(batch["occ_mask"][..., :5].all()) and not bool(batch["occ_mask"][..., 5:].any())
    assert bool((disp[~batch["occ_mask"]] == 5).all()) and bool((disp[batch["occ_mask"]] == 0).all())
    assert bool(batch["occ_mask_right"][..., -5:].all()) and not bool(batch["occ_mask_right"][..., :-5].any())


def test_a_training_step_lowers_the_loss_and_the_benchmark_reports_it():
    # The benchmark's step is a real one: a few plain gradient steps on its batch lower the loss.
    torch.manual_seed(0)
    net = sttr.build(SMALL).train()
    batch = synthetic_training_batch((160, 128), 1, disparity_px=6)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(4):
        out = net(batch["left"], batch["right"], stride=2, disp=batch["disp"], occ_mask=batch["occ_mask"],
                  occ_mask_right=batch["occ_mask_right"])
        loss = sttr_losses(out, batch["disp"], batch["occ_mask"])["aggregated"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0]
    result = bench_sttr_train_step((160, 128), batch=1, stride=2, runs=1, model=SMALL, checkpointing=True)
    assert result.seconds_per_step > 0 and result.peak_rss_gb > 0 and result.checkpointing
    assert not bench_sttr_train_step((160, 128), batch=1, stride=2, runs=1, model=SMALL).checkpointing
    with pytest.raises(ValueError, match="precision"):
        bench_sttr_train_step((160, 128), precision="half", model=SMALL)


def test_auto_checkpointing_recomputes_only_what_would_not_fit(monkeypatch):
    import endostereo.sttr.transformer as transformer

    net = sttr.build({}).train()  # the published configuration: 8 heads, 6 layers
    net.transformer.gradient_checkpointing = "auto"
    # 512 x 128 crops, batch 2, stride 3: 86 lines of 171 positions keep about 3.9 GB of maps.
    # On torch's operators, 86 lines of 171 positions keep about 3.9 GB of W x W maps; on the
    # fused kernel, which keeps none, about 1.1 GB.
    kept = net.transformer.kept_attention_bytes(86, 171)
    assert 3.5e9 < kept < 4.5e9
    assert 1.0e9 < net.transformer.kept_attention_bytes(86, 171, fused=True) < 2.0e9
    cpu = torch.device("cpu")
    with fused_attention.enabled(False):
        monkeypatch.setattr(transformer, "device_memory_bytes", lambda device: 24 << 30)
        assert not net.transformer.checkpoints(86, 171, cpu)
        monkeypatch.setattr(transformer, "device_memory_bytes", lambda device: 8 << 30)
        assert net.transformer.checkpoints(86, 171, cpu)
    if fused_attention.available():
        assert not net.transformer.checkpoints(86, 171, cpu)  # 8 GB hold what the kernel keeps
        monkeypatch.setattr(transformer, "device_memory_bytes", lambda device: 2 << 30)
        assert net.transformer.checkpoints(86, 171, cpu)
    net.eval()
    assert not net.transformer.checkpoints(86, 171, cpu)


@pytest.mark.parametrize("checkpointing", [True, False])
def test_training_gradients_do_not_depend_on_checkpointing_or_row_chunks(monkeypatch, checkpointing):
    torch.manual_seed(1)
    net = sttr.build(SMALL).train()
    batch = synthetic_training_batch((160, 128), 1, disparity_px=4)
    branches = PinnedBranches(monkeypatch)

    def gradients(dtype, recompute, row_budget_mb):
        def run():
            model = copy.deepcopy(net).to(dtype)
            model.transformer.gradient_checkpointing = recompute
            data = {k: v.to(dtype) if v.is_floating_point() else v for k, v in batch.items()}
            out = model(data["left"], data["right"], stride=2, disp=data["disp"], occ_mask=data["occ_mask"],
                        occ_mask_right=data["occ_mask_right"], row_budget_mb=row_budget_mb)
            sttr_losses(out, data["disp"], data["occ_mask"])["aggregated"].backward()
            return {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
        return run

    assert net.rows_per_chunk(80, 0.3) < 64 <= net.rows_per_chunk(80, 48)  # 64 lines: chunked / all at once
    # Against a float64 run of all lines at once, the chunked (and recomputed) float32 gradients
    # are as accurate as the float32 ones of all lines at once.
    reference = branches.reference(gradients(torch.float64, False, 48))
    whole = branches.replayed(gradients(torch.float32, False, 48))
    assert_as_accurate(branches.replayed(gradients(torch.float32, checkpointing, 0.3)), whole, reference)


def test_bfloat16_training_gradients_stay_close_to_float32():
    torch.manual_seed(2)
    net = sttr.build(SMALL).train()
    batch = synthetic_training_batch((160, 128), 1, disparity_px=4)
    grads = []
    for dtype in (None, torch.bfloat16):
        with torch.autocast("cpu", dtype=dtype or torch.bfloat16, enabled=dtype is not None):
            out = net(batch["left"], batch["right"], stride=2, disp=batch["disp"], occ_mask=batch["occ_mask"],
                      occ_mask_right=batch["occ_mask_right"])
        out = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in out.items()}
        net.zero_grad()
        sttr_losses(out, batch["disp"], batch["occ_mask"])["aggregated"].backward()
        grads.append(torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None]))
    assert bool(torch.isfinite(grads[1]).all())
    cosine = torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0)
    assert cosine > 0.9


def test_bench_sttr_train_command_prints_json_and_refuses_an_empty_batch(capsys):
    import json

    from endostereo.cli import main

    assert main(["bench", "sttr-train", "--size", "160x128", "--batch", "1", "--stride", "2", "--runs", "1",
                 "--model", "default", "--checkpointing", "on", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["size"] == [160, 128] and report["batch"] == 1 and report["checkpointing"] is True
    assert report["seconds_per_step"] > 0
    assert main(["bench", "sttr-train", "--batch", "0"]) == 2
    assert "--batch and --runs must be at least 1, got 0" in capsys.readouterr().err
