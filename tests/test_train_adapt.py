"""Self-supervised adaptation: its signals, that it lowers its loss, that the guard refuses worse
weights, and the doors (``endostereo adapt``, ``reconstruct --adapt``, ``evaluate --adapt``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from endostereo import sttr
from endostereo.cli import main
from endostereo.errors import InputError
from endostereo.synth.recording import SynthConfig, write_recording
from endostereo.synth.shapes import ShapesStereoDataset
from endostereo.train.adapt import ADAPT_PARTS, AdaptConfig, adapt, crop_labels, recording_pairs, split_pairs, step_loss
from endostereo.train.selfsup import Labels, classical_labels, photometric_error, smoothness, warp_right_to_left
from tests.conftest import shared_path

TINY = {"channel_dim": 16, "nheads": 2, "num_attn_layers": 1, "cal_num_blocks": 1, "cal_feat_dim": 8,
        "cal_expansion_ratio": 2}


def _pair(seed: int = 2, size: tuple[int, int] = (192, 160)):
    sample = ShapesStereoDataset(size=size, seed=seed, length=1)[0]
    return sample["left"], sample["right"], sample["disp"]


def test_warping_the_right_view_at_the_true_disparity_reproduces_the_left():
    rng = np.random.default_rng(0)
    right = torch.from_numpy(rng.random((1, 3, 32, 64), dtype=np.float32))
    disparity = torch.full((1, 32, 64), 5.0)
    left = torch.zeros_like(right)
    left[..., 5:] = right[..., :-5]  # x_right = x_left - 5
    warped, inside = warp_right_to_left(right, disparity)
    assert not inside[..., :5].any() and inside[..., 5:].all()
    assert torch.allclose(warped[..., 5:], left[..., 5:], atol=1e-5)
    error, _ = photometric_error(left, right, disparity)
    wrong, _ = photometric_error(left, right, disparity + 2)
    assert error[..., 8:-8].mean() < 1e-4 < wrong[..., 8:-8].mean()


def test_smoothness_is_zero_for_a_constant_disparity_and_lower_across_image_edges():
    flat = torch.full((1, 16, 16), 7.0)
    image = torch.zeros(1, 3, 16, 16)
    assert smoothness(flat, image) == 0
    step = flat.clone()
    step[..., 8:] = 9.0
    edge = image.clone()
    edge[..., 8:] = 1.0  # the disparity step lies on an image edge: cheaper there
    assert smoothness(step, edge) < smoothness(step, image)


def test_classical_labels_are_reliable_matches_and_their_failures_are_candidates():
    left, right, truth = _pair()
    labels = classical_labels(left, right, max_disparity_px=64)
    labelled = labels.disparity_px > 0
    assert 0.3 < labels.density < 1 and not (labelled & labels.occluded).any()
    assert np.median(np.abs(labels.disparity_px[labelled] - truth[labelled])) < 1.0


def test_split_keeps_pairs_aside_and_uses_a_lone_pair_for_both():
    assert split_pairs(1, 4) == ([0], [0])
    train, held = split_pairs(10, 4)
    assert held == [2, 6] and sorted(train + held) == list(range(10))
    train, held = split_pairs(24, 4, most=2)
    assert held == [2, 22] and len(train) == 22
    with pytest.raises(InputError):
        split_pairs(0, 4)
    with pytest.raises(InputError, match="at least 128"):
        AdaptConfig(crop=(100, 128))


def test_a_crop_drops_the_labels_whose_match_lies_left_of_it():
    disparity = np.full((4, 10), 3.0, np.float32)
    occluded = np.zeros((4, 10), bool)
    occluded[:, 1] = occluded[:, 6] = True
    cropped = crop_labels(Labels(disparity, occluded), slice(0, 4), slice(4, 10))
    # Crop columns 0-2 would match at -3..-1: outside the right crop.
    assert (cropped.disparity_px[:, :3] == 0).all() and (cropped.disparity_px[:, 3:] == 3).all()
    # Column 6 of the image (crop column 2) was an occlusion candidate; outside, it is dropped too.
    assert not cropped.occluded.any()
    whole = crop_labels(Labels(disparity, occluded), slice(0, 4), slice(0, 10))
    assert whole.occluded[:, 6].all() and not whole.occluded[:, 1].any() and (whole.disparity_px[:, :3] == 0).all()


def test_adaptation_lowers_its_loss_and_its_held_out_score():
    left, right, _ = _pair()
    torch.manual_seed(0)
    model = sttr.build(TINY)
    cfg = AdaptConfig(minutes=0, max_steps=16, crop=(160, 128), lr=1e-3, score_every=4, max_disparity_px=64)
    result = adapt(model, [(left, right)], cfg, progress=False)
    assert result.steps == 16 and result.improved and result.score_after < result.score_before

    labels = classical_labels(left, right, 64)
    crop = (slice(16, 144), slice(16, 176))
    cropped = crop_labels(labels, *crop)  # as adaptation crops them
    with torch.no_grad():
        before = step_loss(model.train(), model, left[crop], right[crop], cropped, cfg)["loss"]
        after = step_loss(result.model.train(), model, left[crop], right[crop], cropped, cfg)["loss"]
    assert float(after) < float(before)


@pytest.mark.parametrize("train, frozen, learning", [("matching", ("backbone", "tokenizer"), ("transformer", "regression_head")),
                                                    ("head", ("backbone", "tokenizer", "transformer"), ("regression_head",))])
def test_adaptation_changes_only_the_parts_it_is_told_to(train, frozen, learning):
    left, right, _ = _pair()
    torch.manual_seed(0)
    model = sttr.build(TINY)
    cfg = AdaptConfig(minutes=0, max_steps=8, crop=(160, 128), lr=1e-3, score_every=4, max_disparity_px=64, train=train)
    result = adapt(model, [(left, right)], cfg, progress=False)
    assert result.improved  # else the start comes back and nothing below could fail
    assert result.to_dict()["config"]["train"] == train
    for name in frozen:
        start, after = getattr(model, name).state_dict(), getattr(result.model, name).state_dict()
        assert all(torch.equal(v, start[k]) for k, v in after.items()), name
    for name in learning:
        start, after = getattr(model, name).state_dict(), getattr(result.model, name).state_dict()
        assert any(not torch.equal(v, start[k]) for k, v in after.items()), name
    with pytest.raises(InputError, match="parts to adapt"):
        AdaptConfig(train="backbone")


def test_the_adapt_command_offers_every_part_adaptation_knows(capsys):
    with pytest.raises(SystemExit):
        main(["adapt", "--help"])
    assert "--adapt-train {" + ",".join(ADAPT_PARTS) + "}" in capsys.readouterr().out


def test_the_guard_never_returns_weights_worse_than_the_start():
    left, right, _ = _pair()
    model = sttr.load("default")
    cfg = AdaptConfig(minutes=0, max_steps=2, crop=(160, 128), lr=10.0, score_every=1, max_disparity_px=64)
    result = adapt(model, [(left, right)], cfg, progress=False)
    assert not result.improved and result.score_after == result.score_before
    # At least one step was taken and scored worse; the start was kept.
    assert len(result.history) >= 2 and all(h["held_out_score"] > result.score_before for h in result.history[1:])
    start = model.state_dict()
    assert all(torch.equal(v, start[k]) for k, v in result.model.state_dict().items())


@pytest.fixture(scope="module")
def small_case(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("adapt") / "case"
    write_recording(folder, SynthConfig(size=(192, 160), frames=3, seed=4, motion="static", instruments=1),
                    progress=False)
    return folder


def test_adapt_writes_weights_that_reconstruct_reads(small_case, tmp_path):
    weights = tmp_path / "adapted.pt"
    code = main(["adapt", str(small_case), "--out", str(weights), "--adapt-steps", "2", "--adapt-crop", "160x128",
                 "--quiet"])
    assert code == 0
    model = sttr.load(weights)
    assert isinstance(model, sttr.STTR)
    meta = json.loads(weights.with_suffix(".json").read_text())
    assert meta["steps"] == 2 and meta["frames"] == [0, 1, 2] and meta["held_out_pairs"] == 1
    assert meta["train_pairs"] == 2 and 0 < meta["label_density"] < 1
    # The written weights are the best the guard saw: the start unless a step scored better.
    start = sttr.load("default").state_dict()
    same = all(torch.equal(v, start[k]) for k, v in model.state_dict().items())
    assert same == (not meta["improved"])


def test_recording_pairs_spread_over_the_range(small_case):
    pairs, indices, largest = recording_pairs(small_case, max_pairs=2)
    assert indices == [0, 2] and len(pairs) == 2 and pairs[0][0].shape == (160, 192, 3) and largest > 0
    with pytest.raises(InputError, match="max-pairs"):
        recording_pairs(small_case, max_pairs=0)


def test_reconstruct_adapts_first_and_resume_reuses_the_weights(small_case, tmp_path):
    out = tmp_path / "out"
    args = ["reconstruct", str(small_case), "--out", str(out), "--adapt", "1", "--adapt-steps", "1",
            "--adapt-crop", "160x128", "--rerun", "off", "--quiet"]
    assert main(args) == 0
    weights = out / "adapted_sttr.pt"
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "complete" and report["settings"]["matching"]["model"] == str(weights)
    assert report["matcher"]["name"] == "sttr+sgbm"  # the default matcher runs the adapted network
    stamp = weights.stat().st_mtime_ns
    assert main(args + ["--resume"]) == 0
    assert weights.stat().st_mtime_ns == stamp
    assert main(["reconstruct", str(small_case), "--out", str(out), "--adapt", "1", "--matcher", "sgbm"]) == 2


def test_resume_with_adapt_refuses_a_run_made_with_other_weights(small_case, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["reconstruct", str(small_case), "--out", str(out), "--rerun", "off", "--quiet"]) == 0
    code = main(["reconstruct", str(small_case), "--out", str(out), "--adapt", "1", "--adapt-steps", "1",
                 "--rerun", "off", "--quiet", "--resume"])
    assert code == 2 and "cannot resume" in capsys.readouterr().err
    assert not (out / "adapted_sttr.pt").exists()  # refused before adapting


def test_evaluate_adapt_reports_before_and_after(tmp_path):
    path = shared_path("data", "middlebury2014_motorcycle_quarter")
    out = tmp_path / "evaluate_adapt.json"
    code = main(["evaluate", str(path), "--dataset", "middlebury", "--adapt", "1", "--adapt-steps", "1",
                 "--adapt-crop", "256x128", "--json", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    assert set(report["before"]) == set(report["total"]) and report["adaptation"]["steps"] == 1
    assert report["matcher"]["name"] == "sttr+sgbm"  # adapted STTR, checked by SGBM as reconstruct does
    # The shared samples' bar for the default (docs/model-card.md): a 3 px error below 10 %.
    assert 0 < report["before"]["px3_error"] < 10
    # Unless the step scored better on the held-out measure, the scores after are those before.
    if not report["adaptation"]["improved"]:
        assert report["total"] == report["before"]


def test_smoothness_stays_bounded_when_the_disparity_is_near_zero():
    image = torch.zeros(1, 3, 16, 16)
    tiny = torch.zeros(1, 16, 16)
    tiny[..., ::2] = 1e-3  # a near-zero, jagged prediction, as an untrained network makes
    assert smoothness(tiny, image) < 1e-2
