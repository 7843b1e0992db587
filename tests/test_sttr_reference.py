"""STTR computes the published function: every recorded reference vector, the key layouts, the
losses and the published checkpoint format."""
from __future__ import annotations

import torch
import pytest

import endostereo.sttr as sttr
import endostereo.sttr.model as sttr_model
from endostereo.sttr.losses import PX_THRESHOLD, sttr_losses, sttr_metrics
from tests.conftest import shared_path
from tests.float64_reference import TIE_GAP

VECTORS = ["small_s3", "small_s2_odd", "small_s1", "softmax_s3", "nocal_s3", "nopos_s3",
           "default_s3", "light_s4", "small_light_s4"]


def _vector(name: str) -> dict:
    return torch.load(shared_path("sttr_reference", "vectors", f"{name}.pt"), weights_only=True)


def _model(v: dict) -> sttr.STTR:
    model = sttr.build(v["config"])
    model.load_state_dict(v["state_dict"], strict=True)
    return model


def _stride(v: dict):
    return None if v["config"]["variant"] == "light" else v["stride"]


def _raw_attention(model: sttr.STTR, v: dict) -> torch.Tensor:
    """The transformer's raw attention of every sampled row (rows x W x W), as the model runs it."""
    chunks = []
    forward = model.transformer.forward

    def spy(*args, **kwargs):
        chunks.append(forward(*args, **kwargs))
        return chunks[-1]

    model.transformer.forward = spy
    try:
        with torch.no_grad():
            model(v["left"], v["right"], stride=_stride(v))
    finally:
        model.transformer.forward = forward
    return torch.cat(chunks)


def _match_gaps(model: sttr.STTR, v: dict) -> torch.Tensor:
    """Relative gap between the best and second-best matching probability of every low-resolution
    pixel (rows x W), from the model's own matching."""
    with torch.no_grad():
        match = model.regression_head.match(_raw_attention(model, v))[..., :-1, :-1]
    top = match.topk(2, dim=-1).values
    return (top[..., 0] - top[..., 1]) / top[..., 0]


@pytest.mark.parametrize("name", VECTORS)
def test_inference_matches_published_outputs(name):
    v = _vector(name)
    model = _model(v).eval()
    with torch.no_grad():
        out = model(v["left"], v["right"], stride=_stride(v))
    ref = v["outputs"]
    assert out["disparity"].shape == ref["disp_pred"].shape
    assert (out["occlusion"] - ref["occ_pred"]).abs().max() <= 1e-4
    # Winner-take-all picks the best match of each pixel; where two are tied to float rounding
    # (small_s2_odd has one such pixel), the summation order of the thread count in use decides,
    # and the context adjustment layer spreads that pixel's disparity around it. Every other
    # pixel must match.
    flipped = (out["disparity_low_res"] - ref["disp_pred_low_res"]).abs()[0] > 1e-3
    near_flip = torch.zeros(out["disparity"].shape[1:], dtype=torch.bool)
    if flipped.any():
        assert flipped.sum() <= max(1, flipped.numel() // 1000)
        assert (_match_gaps(model, v).view(flipped.shape)[flipped] < 1e-4).all(), "a mismatch that is no tie"
        for r, c in torch.nonzero(flipped).tolist():  # the layer's reach around each tie, px
            y, x = int(out["sampled_rows"][r]), int(out["sampled_cols"][c])
            near_flip[max(0, y - 16):y + 17, max(0, x - 16):x + 17] = True
    off = (out["disparity"] - ref["disp_pred"]).abs()[0] > 5e-3
    assert not (off & ~near_flip).any()


@pytest.mark.parametrize("name", ["small_s3", "small_light_s4", "small_s1"])
def test_raw_attention_matches_published(name):
    v = _vector(name)
    model = _model(v).eval()
    ref = v["intermediate"]["transformer_raw_attention"][0]
    raw = _raw_attention(model, v).view(ref.shape)
    finite = torch.isfinite(ref)
    assert torch.equal(finite, torch.isfinite(raw)), "the x_R <= x_L mask differs"
    assert (raw[finite] - ref[finite]).abs().max() <= 1e-3


class _FlippedTie:
    """``windowed_disparity`` that finds the near-ties of winner-take-all (relative gap below
    TIE_GAP, pixels numbered in the order the model matches them) and, for the pixel ``flip``,
    takes the second-best match instead (raised to the next float above the best)."""

    def __init__(self, monkeypatch) -> None:
        self.flip: int | None = None
        self.ties: list[int] = []
        self.first = 0
        windowed = sttr_model.windowed_disparity
        monkeypatch.setattr(sttr_model, "windowed_disparity", lambda match, occ=None: windowed(self._match(match), occ))

    def _match(self, match: torch.Tensor) -> torch.Tensor:
        top = match.detach().topk(2, dim=-1)
        pixel = torch.arange(self.first, self.first + top.indices[..., 0].numel()).view(top.indices.shape[:-1])
        self.first += pixel.numel()
        if self.flip is None:
            gap = (top.values[..., 0] - top.values[..., 1]) / top.values[..., 0]
            self.ties += pixel[gap < TIE_GAP].tolist()
            return match
        here = pixel == self.flip
        above = torch.nextafter(top.values[..., 0], torch.tensor(float("inf")))
        raise_by = torch.where(here, above - top.values[..., 1], 0)[..., None]
        return match + torch.zeros_like(match).scatter_(-1, top.indices[..., 1:2], raise_by)


@pytest.mark.parametrize("name", [n for n in VECTORS if n not in ("default_s3", "light_s4")])
def test_training_losses_and_metrics_match_published(name, monkeypatch):
    v = _vector(name)
    t = v["train"]
    ties = _FlippedTie(monkeypatch)

    def step():
        ties.first = 0
        model = _model(v).train()
        out = model(v["left"], v["right"], stride=_stride(v), disp=t["disp"], occ_mask=t["occ_mask"],
                    occ_mask_right=t["occ_mask_right"])
        losses = sttr_losses(out, t["disp"], t["occ_mask"])
        values = {k: float(losses[k].detach()) for k in ("rr", "l1_raw", "l1", "occ_be", "aggregated")}
        return model, out, losses, {**values, **sttr_metrics(out["disparity"], out["occlusion"], t["disp"], t["occ_mask"])}

    model, out, losses, got = step()
    # Winner-take-all at a near-tie may pick either match, by the summation order of the CPU and
    # thread count (the published run's included): each tie adds to the tolerance what taking its
    # other match changes.
    slack = dict.fromkeys(got, 0.0)
    for pixel in list(ties.ties):
        ties.flip = pixel
        flipped = step()[3]
        slack = {k: slack[k] + abs(flipped[k] - got[k]) for k in got}
    ties.flip = None
    for key in ("rr", "l1_raw", "l1", "occ_be", "aggregated"):
        ref = t["losses"][key]
        assert abs(got[key] - ref) <= 1e-4 * abs(ref) + slack[key], key
    # The counts at a threshold: a pixel within the outputs' own tolerance of it (5e-3 px of
    # disparity, 1e-4 of occlusion, as at inference) may fall on either side; each such pixel moves
    # error_px by at most 1 and the IoU by at most 2 / (total_px - such pixels).
    valid = t["disp"] > 0
    err = (out["disparity"].detach() - t["disp"]).abs()[valid]
    near_error = int(((err - PX_THRESHOLD).abs() <= 5e-3).sum())
    near_occlusion = int(((out["occlusion"].detach() - 0.5).abs() <= 1e-4).sum())
    assert abs(got["error_px"] - t["losses"]["error_px"]) <= near_error + slack["error_px"]
    assert got["total_px"] == t["losses"]["total_px"]
    assert got["epe"] == pytest.approx(t["losses"]["epe"], rel=1e-4, abs=slack["epe"])
    iou_slack = 2 * near_occlusion / (got["total_px"] - near_occlusion) + slack["iou"]
    assert got["iou"] == pytest.approx(t["losses"]["iou"], rel=1e-4, abs=iou_slack)
    losses["aggregated"].backward()
    assert model.regression_head.phi.grad is not None


def _published_keys(name: str) -> dict[str, str]:
    rows = shared_path("sttr_reference", name).read_text().splitlines()
    return dict(line.split("\t")[:2] for line in rows if line and not line.startswith("#"))


@pytest.mark.parametrize("keys_file,variant", [("keys_sttr.tsv", "sttr"), ("keys_sttr_light.tsv", "light")])
def test_published_key_layout_loads_strictly(keys_file, variant):
    published = _published_keys(keys_file)
    model = sttr.build({"variant": variant})
    ours = {k: "x".join(map(str, t.shape)) or "scalar" for k, t in model.state_dict().items()}
    assert set(ours) == set(published)
    for key, shape in published.items():
        assert ours[key] == shape, key
    state = {k: torch.randn(t.shape) if t.is_floating_point() else t for k, t in model.state_dict().items()}
    fresh = sttr.build({"variant": variant})
    fresh.load_state_dict(state, strict=True)
    assert torch.equal(fresh.regression_head.phi, state["regression_head.phi"])


def test_published_checkpoint_file_loads(tmp_path):
    v = _vector("small_s3")
    state = dict(v["state_dict"])
    # Older torch versions also wrote BatchNorm running statistics; they must be ignored.
    state["backbone.in_conv.1.running_mean"] = torch.zeros(16)
    state["backbone.in_conv.1.running_var"] = torch.ones(16)
    path = tmp_path / "published.pth.tar"
    torch.save({"epoch": 3, "state_dict": state, "best_pred": 0.5}, path)
    model = sttr.load(path, config={"nheads": 4})
    assert model.config.channel_dim == 32 and model.config.num_attn_layers == 2
    assert model.config.cal_num_blocks == 2 and model.config.cal_feat_dim == 8
    with torch.no_grad():
        out = model(v["left"], v["right"], stride=3)
    assert (out["disparity"] - v["outputs"]["disp_pred"]).abs().max() <= 5e-3
