"""Training (smoke test, resume, export), dataset readers and the evaluation metrics."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

import endostereo.sttr as sttr
from endostereo.errors import InputError
from endostereo.matching import MatchResult
from endostereo.train.augment import AugmentConfig
from endostereo.synth.shapes import ShapesStereoDataset
from endostereo.train.datasets import (
    MIXED_LAPAROSCOPY_EVERY, FolderStereoDataset, StereoSample, occlusion_from_disparities, training_dataset,
)
from endostereo.train.evaluate import score
from endostereo.sttr import fused_attention
from endostereo.train.loop import TrainConfig, WeightAverage, export, resolve_precision, train
from tests.conftest import shared_path

TINY = {"channel_dim": 16, "nheads": 2, "num_attn_layers": 1, "cal_num_blocks": 1, "cal_feat_dim": 8,
        "cal_expansion_ratio": 2}


def _cfg(out, steps):
    cfg = TrainConfig(out_dir=str(out), model=dict(TINY), data="synthetic", steps=steps, batch_size=1, render_size=(192, 160),
                      distinct_samples=1, workers=0, save_every=10, precision="fp32", lr=1e-3)
    return replace(cfg, augment=AugmentConfig(crop=(160, 128), probability=0.0))


def _losses(out):
    return [float(r["aggregated"]) for r in csv.DictReader((out / "log.csv").open())]


def test_thirty_steps_on_synthetic_data_reduce_the_loss(tmp_path):
    train(_cfg(tmp_path, 30), progress=False)
    losses = _losses(tmp_path)
    assert len(losses) == 30
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5]), losses
    assert (tmp_path / "loss.png").stat().st_size > 1000
    assert (tmp_path / "checkpoint_last.pt").exists()


def test_training_resumes_where_it_stopped_and_exports(tmp_path):
    init = sttr.save(sttr.build(TINY), tmp_path / "init" / "start.pt")
    run = tmp_path / "run"
    train(replace(_cfg(run, 4), init=str(init)), progress=False)
    train(_cfg(run, 6), progress=False)
    steps = [int(r["step"]) for r in csv.DictReader((run / "log.csv").open())]
    assert steps == [1, 2, 3, 4, 5, 6]
    recorded = json.loads((run / "config.json").read_text())
    assert recorded["init"] == str(init) and recorded["steps"] == 6  # the resume keeps where the weights began
    # A resume at a lower learning rate trains at that rate, not at the one saved with the optimizer.
    train(replace(_cfg(run, 7), lr=1e-5, lr_regression=2e-5), progress=False)
    groups = torch.load(run / "checkpoint_last.pt", weights_only=False)["optimizer"]["param_groups"]
    assert [g["lr"] for g in groups] == [1e-5, 2e-5]
    path = export(run, tmp_path / "weights.pt")
    model = sttr.load(path)
    assert model.config.channel_dim == 16
    assert sttr.load(path).state_dict().keys() == sttr.build(TINY).state_dict().keys()


def test_weight_average_is_the_exponential_moving_average_of_the_steps():
    model = torch.nn.Linear(2, 1)
    with torch.no_grad():
        model.weight.copy_(torch.tensor([[1.0, 2.0]]))
        model.bias.fill_(4.0)
    average = WeightAverage(model, 0.75)
    for target in ([[3.0, 2.0]], [[5.0, -2.0]]):
        with torch.no_grad():
            model.weight.copy_(torch.tensor(target))
        average.update()
    # 0.75 * (0.75 * (1, 2) + 0.25 * (3, 2)) + 0.25 * (5, -2) = 0.75 * (1.5, 2) + (1.25, -0.5)
    np.testing.assert_allclose(average.state_dict_for(model)["weight"].numpy(), [[2.375, 1.0]], rtol=1e-6)
    assert average.state_dict_for(model)["bias"].item() == 4.0  # never moved
    with pytest.raises(InputError, match="decay"):
        WeightAverage(model, 1.0)


def test_training_keeps_a_weight_average_across_a_resume_and_exports_it(tmp_path):
    run = tmp_path / "run"
    train(replace(_cfg(run, 3), ema=0.5), progress=False)
    first = torch.load(run / "checkpoint_last.pt", weights_only=False)
    floats = {k for k, v in first["model"]["state_dict"].items() if v.is_floating_point()}
    assert first["ema_decay"] == 0.5 and set(first["ema"]) == floats and len(floats) > 20
    train(_cfg(run, 4), progress=False)  # resumed without --ema: the average goes on
    state = torch.load(run / "checkpoint_last.pt", weights_only=False)
    assert state["ema_decay"] == 0.5 and state["step"] == 4
    assert json.loads((run / "config.json").read_text())["ema"] == 0.5
    current, averaged = state["model"]["state_dict"], state["ema"]
    # Continued, not restarted: the step-3 average moved half way to the step-4 weights.
    for k in floats:
        torch.testing.assert_close(averaged[k], 0.5 * first["ema"][k] + 0.5 * current[k].float())
    moved = [k for k in current if not torch.equal(current[k], first["model"]["state_dict"][k])]
    lagging = [k for k in moved if not torch.allclose(averaged[k], current[k], rtol=0, atol=1e-6)]
    assert len(moved) > 20 and len(lagging) > 0.8 * len(moved)  # behind the weights it averages
    exported = sttr.load(export(run, tmp_path / "average.pt")).state_dict()
    assert all(torch.equal(exported[k], averaged[k]) for k in averaged)
    assert torch.load(tmp_path / "average.pt", weights_only=False)["meta"]["weights"].startswith("moving average")
    raw = sttr.load(export(run, tmp_path / "current.pt", weights="current")).state_dict()
    assert all(torch.equal(raw[k], current[k]) for k in current)
    train(replace(_cfg(run, 5), ema=0), progress=False)  # --ema 0 drops it
    assert "ema" not in torch.load(run / "checkpoint_last.pt", weights_only=False)
    assert json.loads((run / "config.json").read_text())["ema"] is None
    with pytest.raises(InputError, match="no weight average"):
        export(run, tmp_path / "x.pt", weights="average")
    with pytest.raises(InputError, match="does not exist"):
        export(tmp_path / "nowhere", tmp_path / "x.pt")


def test_a_weight_average_of_another_model_is_refused_with_the_way_out():
    model = sttr.build(TINY)
    saved = {k: v.float() for k, v in model.state_dict().items() if v.is_floating_point()}
    key = next(iter(saved))
    saved[key] = torch.zeros(3)
    with pytest.raises(InputError, match="--ema 0"):
        WeightAverage(model, 0.9, saved)


def test_ctrl_c_saves_the_step_in_progress_and_the_same_command_resumes(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "endostereo", "train", "--out", str(run), "--model-config", json.dumps(TINY),
           "--data", "synthetic", "--batch-size", "1", "--crop", "160x128", "--render-size", "192x160",
           "--save-every", "100000", "--precision", "fp32", "--workers", "1"]
    # Its own process group, as a terminal's Ctrl-C reaches the loader's worker as well.
    proc = subprocess.Popen(cmd + ["--steps", "100000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    log, deadline = run / "log.csv", time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline and (
            not log.exists() or len(log.read_text().splitlines()) < 3):
        time.sleep(0.1)
    assert proc.poll() is None, proc.communicate()[1]  # still training, else its error is shown
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    steps = [int(r["step"]) for r in csv.DictReader(log.open())]
    saved = torch.load(run / "checkpoint_last.pt", weights_only=False)["step"]
    assert saved == steps[-1] >= 2  # no checkpoint was due before Ctrl-C: this one is the stop's
    assert f"step {saved} saved" in err
    resumed = subprocess.run(cmd + ["--steps", str(saved + 2)], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert [int(r["step"]) for r in csv.DictReader(log.open())] == list(range(1, saved + 3))


def test_train_only_cal_changes_the_context_adjustment_layer_and_nothing_else(tmp_path):
    init = sttr.save(sttr.build(TINY), tmp_path / "init.pt")
    before = {k: v.clone() for k, v in sttr.load(init).state_dict().items()}
    run = tmp_path / "cal"
    train(replace(_cfg(run, 5), init=str(init), train_only="cal"), progress=False)
    after = torch.load(run / "checkpoint_last.pt", weights_only=False)["model"]["state_dict"]
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("regression_head.cal.") for k in changed), sorted(changed)
    assert any(k.startswith("regression_head.cal.occ_head") for k in changed)  # the occlusion head learns too
    groups = torch.load(run / "checkpoint_last.pt", weights_only=False)["optimizer"]["param_groups"]
    assert [g["lr"] for g in groups] == [2e-4]  # the regression head's rate (lr_regression)
    with pytest.raises(ValueError, match="another train_only setting"):
        train(_cfg(run, 6), progress=False)
    with pytest.raises(ValueError, match="train_only must be one of"):
        train(replace(_cfg(tmp_path / "bad", 1), train_only="transformer"), progress=False)


def test_mixed_data_interleaves_shapes_and_laparoscopy_at_the_crop_size():
    data = training_dataset("mixed", 8, crop=(160, 128), render_size=(256, 192), seed=3)
    items = [data[i] for i in range(MIXED_LAPAROSCOPY_EVERY)]
    assert all(item["left"].shape == (128, 160, 3) and item["disp"].shape == (128, 160) for item in items)
    # Flying shapes are drawn from their own generator, so a second dataset gives the same pixels.
    again = training_dataset("mixed", 8, crop=(160, 128), render_size=(256, 192), seed=3)
    assert np.array_equal(again[0]["left"], items[0]["left"])
    shapes = ShapesStereoDataset(size=(160, 128), seed=3, length=8)
    assert np.array_equal(items[0]["left"], shapes[0]["left"])
    assert not np.array_equal(items[-1]["left"], shapes[MIXED_LAPAROSCOPY_EVERY - 1]["left"])
    with pytest.raises(ValueError, match="unknown training data"):
        training_dataset("flying", 8, crop=(160, 128))


@pytest.mark.parametrize("capabilities, kernel, expected", [({"amx_bf16": True, "avx2": True}, False, "bf16"),
                                                            ({"avx512_bf16": True}, False, "bf16"),
                                                            ({"avx2": True, "avx512": True}, False, "fp32"),
                                                            ({}, False, "fp32"),
                                                            ({"amx_bf16": True, "avx2": True}, True, "fp32"),
                                                            ({"avx2": True}, True, "fp32")])
def test_auto_precision_is_bf16_only_where_the_cpu_multiplies_it_and_no_fused_kernel_runs(
        monkeypatch, capabilities, kernel, expected):
    # The fused attention kernel trains in float32 only, faster than bfloat16 on torch's operators.
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: capabilities)
    monkeypatch.setattr(fused_attention, "available", lambda: kernel)
    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu) == expected
    assert [resolve_precision(p, cpu) for p in ("bf16", "fp32")] == ["bf16", "fp32"]
    with pytest.raises(InputError, match="precision"):
        resolve_precision("int8", cpu)


@pytest.mark.parametrize("capabilities, expected", [({"amx_bf16": True}, "bf16"), ({"avx2": True}, "fp32")])
def test_a_run_records_the_precision_auto_resolved_to(tmp_path, monkeypatch, capabilities, expected):
    # config.json records what ran, not "auto", so a resume on other hardware is visible.
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: capabilities)
    monkeypatch.setattr(fused_attention, "available", lambda: False)
    real_autocast, used = torch.autocast, []

    def autocast(device_type, dtype=None, enabled=True, **kwargs):
        used.append(dtype if enabled else None)
        return real_autocast(device_type, dtype=dtype, enabled=enabled, **kwargs)

    monkeypatch.setattr(torch, "autocast", autocast)
    train(replace(_cfg(tmp_path, 1), precision="auto"), progress=False)
    assert json.loads((tmp_path / "config.json").read_text())["precision"] == expected
    # The step's outer autocast; the model turns it off inside for its float32-only parts.
    assert used and used[0] == (torch.bfloat16 if expected == "bf16" else None)
    assert (torch.bfloat16 in used) == (expected == "bf16")


def test_train_cli_help_teaches():
    out = subprocess.run([sys.executable, "-m", "endostereo", "train", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--init" in out.stdout and "resumes" in out.stdout and "shapes" in out.stdout


def test_occlusion_from_disparities_agrees_with_scene_flow_masks():
    data = FolderStereoDataset(shared_path("data", "sceneflow_flyingthings3d_A0032_0006"), "sceneflow")
    sample = data[0]
    occ_l, _ = occlusion_from_disparities(sample.disp, sample.disp_right)
    agreement = (occ_l == sample.occ_mask).mean()
    assert agreement > 0.97, agreement
    assert occ_l.sum() > 0.5 * sample.occ_mask.sum()


def test_dataset_readers_on_shared_samples():
    mb = FolderStereoDataset(shared_path("data", "middlebury2014_motorcycle_quarter"), "middlebury")[0]
    assert mb.left.shape == (497, 741, 3) and mb.occ_mask.any()
    assert not (mb.valid & ~mb.occ_mask & (mb.disp <= 0)).any(), "scored pixels must have a disparity"
    sc = FolderStereoDataset(shared_path("data", "scared_d1_keyframe1_rectified"), "scared")[0]
    assert sc.left.shape == (1024, 1080, 3) and sc.occ_mask.mean() > 0 and sc.valid.mean() > 0.3
    assert not (sc.disp > 0).any()  # occlusion labels only


def _sample(disp, occ):
    h, w = disp.shape
    img = np.zeros((h, w, 3), np.uint8)
    return StereoSample("s", img, img, disp.astype(np.float32), (disp > 0) | occ, occ)


def test_score_follows_the_paper_rules():
    disp = np.full((4, 4), 10.0)
    occ = np.zeros((4, 4), bool)
    occ[0, 0] = True
    disp[0, 0] = 0.0
    perfect = MatchResult(disp.astype(np.float32), occ.astype(np.float32), np.ones((4, 4), np.float32))
    m = score(perfect, _sample(disp, occ)).metrics()
    assert m["px3_error"] == 0.0 and m["epe"] == 0.0 and m["occ_iou"] == 1.0 and m["density"] == 100.0
    # A pixel flagged occluded counts as disparity 0: an error of 10 px on 1 of 15 scored pixels.
    flagged = perfect.occlusion_prob.copy()
    flagged[2, 2] = 0.9
    m = score(MatchResult(perfect.disparity_px, flagged, perfect.confidence), _sample(disp, occ)).metrics()
    assert m["px3_error"] == pytest.approx(100 / 15) and m["epe"] == pytest.approx(10 / 15)
    assert m["density"] == pytest.approx(100 * 14 / 15) and m["occ_iou"] < 1.0


def test_generic_layout_reads_an_8_bit_disparity_png_with_0_as_unknown(tmp_path):
    # The layout benchmarks/packaged_pair.py lays Middlebury 2006 Aloe out in (JPEG views, its
    # disparity an 8-bit PNG in px): zeros are no ground truth and are not scored.
    for sub in ("left", "right", "disparity"):
        (tmp_path / sub).mkdir()
    rng = np.random.default_rng(0)
    view = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "left" / "aloe.jpg"), view)
    cv2.imwrite(str(tmp_path / "right" / "aloe.jpg"), view)
    disp = np.full((20, 30), 17, np.uint8)
    disp[:, :4] = 0
    cv2.imwrite(str(tmp_path / "disparity" / "aloe.png"), disp)
    sample = FolderStereoDataset(tmp_path, "generic")[0]
    assert sample.left.shape == (20, 30, 3) and sample.disp.dtype == np.float32
    assert (sample.disp[:, 4:] == 17.0).all() and not sample.valid[:, :4].any() and sample.valid[:, 4:].all()
    # A prediction 17 px everywhere is perfect on the known pixels; 13 px is wrong on all of them.
    for value, error in ((17.0, 0.0), (13.0, 100.0)):
        guess = MatchResult(np.full((20, 30), value, np.float32), np.zeros((20, 30), np.float32),
                            np.ones((20, 30), np.float32))
        m = score(guess, sample).metrics()
        assert m["px3_error"] == error and m["scored_px"] == 20 * 26


def test_evaluate_cli_writes_json(tmp_path):
    out = tmp_path / "mb.json"
    res = subprocess.run([sys.executable, "-m", "endostereo", "evaluate",
                          str(shared_path("data", "middlebury2014_motorcycle_quarter")), "--dataset", "middlebury",
                          "--matcher", "sgbm", "--json", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    report = json.loads(out.read_text())
    assert 0 < report["total"]["px3_error"] < 100 and report["total"]["scored_px"] > 100000


def test_evaluate_matches_wide_pairs_at_a_fraction_of_their_size_when_asked(tmp_path):
    from endostereo.cli import main

    out = tmp_path / "half.json"
    assert main(["evaluate", str(shared_path("data", "middlebury2014_motorcycle_quarter")), "--dataset", "middlebury",
                 "--matcher", "sttr", "--sttr-max-width", "400", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["matcher"]["max_width_px"] == 400
    # At half size the disparities are still found: far from the 91 % of a matcher that fails.
    assert report["total"]["px3_error"] < 40 and report["total"]["density"] > 90


def test_evaluate_bounds_sgbm_by_half_the_width_in_the_consensus_and_by_the_flag_otherwise():
    from endostereo.cli.evaluate import SGBM_MAX_DISPARITY, _sgbm_window

    assert _sgbm_window("sttr+sgbm", None, 741) == ((0, 370), 741)  # STTR's window, at most W / 2
    assert _sgbm_window("sgbm", None, 741) == ((0, SGBM_MAX_DISPARITY - 1), None)
    assert _sgbm_window("sttr+sgbm", 100, 741) == ((0, 111), None)  # the flag, rounded up to 16
    assert _sgbm_window("sttr", 200, 741) == ((0, 207), None)


#: What the shipped weights must reach: a plain OpenCV SGBM's 3 px errors on the two samples with
#: disparity ground truth, and an occlusion IoU of 0.9 on SCARED (docs/model-card.md).
SHIPPED_BARS = {"middlebury2014_motorcycle_quarter": ("middlebury", "px3_error", 13.9),
                "sceneflow_flyingthings3d_A0032_0006": ("sceneflow", "px3_error", 58.4),
                "scared_d1_keyframe1_rectified": ("scared", "occ_iou", 0.9)}


@pytest.mark.parametrize("sample", sorted(SHIPPED_BARS))
def test_shipped_weights_beat_plain_sgbm_and_find_occlusions(sample):
    from endostereo.matching import SttrMatcher
    from endostereo.train.evaluate import evaluate

    kind, metric, bar = SHIPPED_BARS[sample]
    data = FolderStereoDataset(shared_path("data", sample), kind)
    matcher = SttrMatcher.load("default", stride=3, mode="exact")  # the network alone, at the pair's size
    value = evaluate(matcher, (data[i] for i in range(len(data))), progress=False).total[metric]
    assert (value < bar) if metric == "px3_error" else (value >= bar), (sample, metric, value)


#: What the shipped weights must reach as endostereo runs them (three sizes, refined near depth
#: edges): 3 px error below 10 % on Middlebury and 40 % on Scene Flow, SCARED occlusion IoU at
#: least 0.9 (docs/model-card.md).
DEFAULT_MATCHER_BARS = {"middlebury2014_motorcycle_quarter": 10.0, "sceneflow_flyingthings3d_A0032_0006": 40.0,
                        "scared_d1_keyframe1_rectified": 0.9}


@pytest.mark.parametrize("sample", sorted(SHIPPED_BARS))
def test_three_sizes_and_the_refinement_each_improve_on_the_shipped_network_alone(sample):
    """The default STTR matcher: the median of the full, three-quarter and half size errs less
    than the network at full size, the refinement near depth edges less again, and the occlusion
    output stays above the release bar."""
    from endostereo.matching import MultiScaleMatcher, SttrMatcher
    from endostereo.matching.multiscale import median_of_sizes
    from endostereo.matching.refine import refine_result
    from endostereo.train.evaluate import Counts, score

    kind, metric, _ = SHIPPED_BARS[sample]
    bar = DEFAULT_MATCHER_BARS[sample]
    data = FolderStereoDataset(shared_path("data", sample), kind)
    matcher = MultiScaleMatcher(SttrMatcher.load("default"))  # the default sizes, no max width
    one, three, refined = Counts(), Counts(), Counts()
    with_disparity = metric == "px3_error"
    for i in range(len(data)):
        s = data[i]
        answers = matcher.match_sizes(s.left, s.right)
        one += score(answers[0], s, with_disparity=with_disparity)  # the full size: the network alone
        median = median_of_sizes(answers)
        three += score(median, s, with_disparity=with_disparity)
        refined += score(refine_result(s.left, s.right, median), s, with_disparity=with_disparity)  # default rounds
    one, three, refined = one.metrics(), three.metrics(), refined.metrics()
    if metric == "px3_error":
        assert three["px3_error"] < one["px3_error"] - 0.5 and three["epe"] < one["epe"], (sample, one, three)
        assert refined["px3_error"] < three["px3_error"] - 3.0 and refined["epe"] < three["epe"], (sample, three, refined)
        assert refined["px3_error"] < bar, (sample, refined)
    else:
        assert three["occ_iou"] >= bar and refined["occ_iou"] >= bar, (sample, three, refined)


def test_shapes_without_scikit_image_stop_before_the_run_writes_anything(tmp_path, monkeypatch):
    from importlib import metadata

    import endostereo.synth.photos as photos

    def missing(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(photos.metadata, "distribution", missing)
    photos.load_photos.cache_clear()
    try:
        for data in ("mixed", "shapes"):
            out = tmp_path / data
            with pytest.raises(InputError, match=r"endostereo\[train\]"):
                train(replace(_cfg(out, 2), data=data), progress=False)
            assert not out.exists()
    finally:
        photos.load_photos.cache_clear()
