"""Self-supervised adaptation of STTR to the pairs it will run on (a recording, or a test pair).

No ground truth: each training pair gets sparse labels from SGBM with its left-right check
(:func:`endostereo.train.selfsup.classical_labels`), learnt through the paper's losses, plus the
photometric error of the right view warped into the left on the pixels the network calls visible
and edge-aware smoothness. Occlusion labels are where SGBM's check fails and the starting network
is sure of the occlusion, so adaptation does not wear away STTR's occlusion output.

Guard against collapse: some pairs are kept aside (with a single pair, the pair itself) and
scored with the same labels - the share of labelled pixels the network puts more than 3 px away
or calls occluded (:func:`held_out_score`, %). The best weights by that score are kept; weights
that score worse than the starting ones are never returned. Ctrl-C stops with the best so far.

Why these choices (docs/adapt.md has the measurements): the whole network learns, at a tenth of
the training rate (larger rates made the first steps worse than the start), on random crops of
``crop`` px, which a 2-core CPU steps through in seconds.
"""
from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import endostereo.sttr as sttr
from endostereo.depth import DEFAULT_DEPTH_RANGE_MM, disparity_range_px
from endostereo.errors import InputError
from endostereo.io.frames import FrameRange, SkippedFrame
from endostereo.matching import torch_device
from endostereo.pipeline.recording import open_recording
from endostereo.sttr.losses import sttr_losses
from endostereo.sttr.model import STTR
from endostereo.sttr.predict import check_pair, normalise, predict
from endostereo.sttr.runtime import keep_freed_memory
from endostereo.train.selfsup import Labels, classical_labels, photometric_error, smoothness

#: A held-out pixel counts as wrong when the network is further than this from its label, px.
HELD_OUT_THRESHOLD_PX = 3.0
#: Which parts of the network adaptation may change (AdaptConfig.train): each name's submodules of
#: STTR that learn, none named meaning the whole network.
ADAPT_PARTS: dict[str, tuple[str, ...]] = {"all": (), "matching": ("transformer", "regression_head"),
                                           "head": ("regression_head",)}
#: Crops in a row whose loss is not finite after which adaptation stops (with the best so far).
MAX_NON_FINITE_STEPS = 3


@dataclass(frozen=True)
class AdaptConfig:
    """How to adapt.

    Attributes:
        minutes: wall-time budget (the last step and the last held-out score may run over).
        max_steps: stop after this many steps too (None: only the time limit).
        crop: (width, height) of the training crops, px (clipped to the images).
        lr: learning rate of the feature extractor and transformer (the head gets twice it).
        stride: attention stride, as at inference.
        distill_weight, photometric_weight, smoothness_weight: weights of the three signals.
        score_every: steps between held-out scores.
        held_out_every: every n-th pair is held out (with fewer than two pairs: the pair itself).
        max_held_out: at most this many held-out pairs are scored (evenly spread), each on its
            centred ``score_crop``: the guard's cost stays a few inferences of that size.
        score_crop: (width, height) of the held-out crops, px (clipped to the images).
        max_disparity_px: the largest disparity SGBM searches for labels, px.
        seed: crops and pair order.
        train: which parts learn (:data:`ADAPT_PARTS`): "all"; "matching" (the transformer and
            the regression head; the feature extractor is frozen, so no gradient flows through
            its full-resolution convolutions); "head" (the regression head alone).
    """

    minutes: float = 5.0
    max_steps: int | None = None
    crop: tuple[int, int] = (384, 192)
    lr: float = 1e-5
    stride: int = 3
    distill_weight: float = 1.0
    photometric_weight: float = 1.0
    smoothness_weight: float = 0.01
    score_every: int = 5
    held_out_every: int = 4
    max_held_out: int = 2
    score_crop: tuple[int, int] = (640, 384)
    max_disparity_px: float = 192.0
    seed: int = 0
    train: str = "all"

    def __post_init__(self) -> None:
        if self.minutes <= 0 and self.max_steps is None:
            raise InputError(f"adaptation needs a positive time budget, got {self.minutes} minutes")
        if self.max_steps is not None and self.max_steps < 1:
            raise InputError(f"max_steps must be >= 1, got {self.max_steps}")
        if min(self.crop) < 128:
            raise InputError(f"crops must be at least 128 x 128 px (STTR's minimum), got {self.crop[0]} x {self.crop[1]}")
        if self.train not in ADAPT_PARTS:
            raise InputError(f"the parts to adapt must be one of {', '.join(ADAPT_PARTS)}, got {self.train!r}")
        if self.lr <= 0 or self.score_every < 1 or self.held_out_every < 2 or self.max_held_out < 1:
            raise InputError("lr must be positive, score_every >= 1, held_out_every >= 2 and max_held_out >= 1")


@dataclass
class AdaptResult:
    """What adaptation did. ``model`` is the best network (the starting one when nothing beat it)."""

    model: STTR
    steps: int
    seconds: float
    score_before: float
    score_after: float
    best_step: int
    train_pairs: int
    held_out_pairs: int
    label_density: float
    interrupted: bool = False
    diverged: bool = False
    history: list[dict] = field(default_factory=list)
    config: dict = field(default_factory=dict)

    @property
    def improved(self) -> bool:
        return self.best_step > 0

    def to_dict(self) -> dict:
        return {"steps": self.steps, "seconds": round(self.seconds, 1), "held_out_score_before": self.score_before,
                "held_out_score_after": self.score_after, "best_step": self.best_step, "improved": self.improved,
                "train_pairs": self.train_pairs, "held_out_pairs": self.held_out_pairs,
                "label_density": round(self.label_density, 4), "interrupted": self.interrupted, "diverged": self.diverged,
                "config": self.config, "history": self.history}


def split_pairs(count: int, every: int, most: int | None = None) -> tuple[list[int], list[int]]:
    """(training indices, held-out indices): every ``every``-th pair from the middle of each
    stretch is held out, at most ``most`` of them (evenly spread; the rest train); with one pair
    it is both."""
    if count < 1:
        raise InputError("adaptation needs at least one stereo pair")
    if count == 1:
        return [0], [0]
    held = [i for i in range(count) if i % every == every // 2] or [count // 2]
    if most is not None and len(held) > most:
        held = [held[int(k)] for k in np.linspace(0, len(held) - 1, most).round()]
    return [i for i in range(count) if i not in held], held


def held_out_score(model: STTR, pairs: list[tuple[np.ndarray, np.ndarray]], labels: list[Labels],
                   stride: int, crop: tuple[int, int] | None = None) -> float:
    """Share of labelled pixels (%) the network places more than 3 px from the label or calls
    occluded, over ``pairs`` (their centred ``crop`` when given): lower is better, 0 agrees with
    every reliable classical match."""
    model.eval()
    wrong = total = 0
    for (left, right), label in zip(pairs, labels):
        if crop is not None:
            rows, cols = _crop_at(None, left.shape[:2], crop)
            left, right, label = left[rows, cols], right[rows, cols], crop_labels(label, rows, cols)
        pred = predict(model, left, right, stride=stride)
        labelled = label.disparity_px > 0
        off = (np.abs(pred.disparity_px - label.disparity_px) > HELD_OUT_THRESHOLD_PX) | (pred.occlusion_prob > 0.5)
        wrong += int((off & labelled).sum())
        total += int(labelled.sum())
    return 100.0 * wrong / max(total, 1)


def _param_groups(model: STTR, lr: float, train: str = "all") -> list[dict]:
    """The optimiser's groups for the parts that learn; the other parameters are frozen (no
    gradient is computed for them, nor through the layers before the first part that learns)."""
    head = list(model.regression_head.parameters())
    learning = [getattr(model, name) for name in ADAPT_PARTS[train]] or [model]
    learning_ids = {id(p) for part in learning for p in part.parameters()}
    for p in model.parameters():
        p.requires_grad_(id(p) in learning_ids)
    head_ids = {id(p) for p in head}
    trunk = [p for p in model.parameters() if id(p) in learning_ids and id(p) not in head_ids]
    return [*([{"params": trunk, "lr": lr}] if trunk else []), {"params": head, "lr": 2 * lr}]


def _crop_at(rng: np.random.Generator | None, size: tuple[int, int], crop: tuple[int, int]) -> tuple[slice, slice]:
    """A ``crop`` (width, height) window of an image of ``size`` (height, width): random, or the
    centred one when ``rng`` is None."""
    (h, w), (cw, ch) = size, (min(crop[0], size[1]), min(crop[1], size[0]))
    if rng is None:
        y, x = (h - ch) // 2, (w - cw) // 2
    else:
        y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    return slice(y, y + ch), slice(x, x + cw)


def crop_labels(labels: Labels, rows: slice, cols: slice) -> Labels:
    """The labels of a crop. A pixel whose match lies left of the crop cannot be matched inside
    it: its label is dropped (neither a disparity nor an occlusion to learn from the crop)."""
    disparity = labels.disparity_px[rows, cols]
    occluded = labels.occluded[rows, cols]
    outside = np.arange(disparity.shape[1], dtype=np.float32)[None, :] - disparity < 0
    return Labels(np.where(outside, 0.0, disparity).astype(np.float32), occluded & ~outside)


def step_loss(model: STTR, teacher: STTR, left: np.ndarray, right: np.ndarray, label: Labels,
              cfg: AdaptConfig) -> dict[str, torch.Tensor]:
    """The adaptation loss of one crop (``left``/``right`` uint8 H x W x 3 and its labels)."""
    device = next(model.parameters()).device
    left_n, right_n = normalise(left, device), normalise(right, device)
    disp = torch.from_numpy(np.ascontiguousarray(label.disparity_px))[None].to(device)
    with torch.no_grad():
        teacher_occ = teacher(left_n, right_n, stride=cfg.stride)["occlusion"]
    occ = torch.from_numpy(np.ascontiguousarray(label.occluded))[None].to(device) & (teacher_occ > 0.9)
    out = model(left_n, right_n, stride=cfg.stride, disp=disp, occ_mask=occ, occ_mask_right=torch.zeros_like(occ))
    terms: dict[str, torch.Tensor] = {}
    paper = sttr_losses(out, disp, occ)
    if paper is not None:
        terms["distill"] = paper["aggregated"]
    left01 = torch.from_numpy(np.ascontiguousarray(left)).to(device).permute(2, 0, 1)[None].float() / 255
    right01 = torch.from_numpy(np.ascontiguousarray(right)).to(device).permute(2, 0, 1)[None].float() / 255
    error, inside = photometric_error(left01, right01, out["disparity"])
    visible = (inside & (out["occlusion"] < 0.5)).float()
    terms["photometric"] = (error * visible).sum() / visible.sum().clamp(min=1)
    terms["smoothness"] = smoothness(out["disparity"], left01)
    terms["loss"] = (cfg.distill_weight * terms.get("distill", torch.zeros((), device=device))
                     + cfg.photometric_weight * terms["photometric"] + cfg.smoothness_weight * terms["smoothness"])
    return terms


def adapt(model: STTR, pairs: list[tuple[np.ndarray, np.ndarray]], cfg: AdaptConfig = AdaptConfig(),
          progress: bool = True) -> AdaptResult:
    """Adapt ``model`` (left untouched) to rectified RGB ``pairs``; returns the best network."""
    for left, right in pairs:
        check_pair(left, right)
    keep_freed_memory(training=True)
    t0 = time.monotonic()
    deadline = t0 + 60.0 * cfg.minutes if cfg.minutes > 0 else None
    train_idx, held_idx = split_pairs(len(pairs), cfg.held_out_every, cfg.max_held_out)
    start = copy.deepcopy(model).eval()
    for p in start.parameters():
        p.requires_grad_(False)
    student = copy.deepcopy(model)
    labels: dict[int, Labels] = {}

    def label_of(i: int) -> Labels:
        if i not in labels:
            labels[i] = classical_labels(*pairs[i], cfg.max_disparity_px)
        return labels[i]

    held_pairs = [pairs[i] for i in held_idx]
    held_labels = [label_of(i) for i in held_idx]
    before = held_out_score(start, held_pairs, held_labels, cfg.stride, cfg.score_crop)
    best_score, best_step, best_state = before, 0, None
    optim = torch.optim.AdamW(_param_groups(student, cfg.lr, cfg.train), weight_decay=1e-4)
    rng = np.random.default_rng(cfg.seed)
    history: list[dict] = [{"step": 0, "held_out_score": round(before, 3), "seconds": 0.0}]
    bar = tqdm(total=cfg.max_steps, desc="adapt", unit="step", disable=not progress)
    bar.set_postfix(held_out=f"{before:.2f}%")
    step, interrupted, diverged, losses, bad_in_a_row = 0, False, False, [], 0
    try:
        while (cfg.max_steps is None or step < cfg.max_steps) and (deadline is None or time.monotonic() < deadline):
            i = train_idx[int(rng.integers(len(train_idx)))]
            left, right = pairs[i]
            rows, cols = _crop_at(rng, left.shape[:2], cfg.crop)
            student.train()
            student.transformer.gradient_checkpointing = "auto"
            terms = step_loss(student, start, left[rows, cols], right[rows, cols], crop_labels(label_of(i), rows, cols), cfg)
            if not torch.isfinite(terms["loss"]):
                bad_in_a_row += 1
                if bad_in_a_row >= MAX_NON_FINITE_STEPS:
                    diverged = True  # the weights are beyond repair: keep the best so far
                    break
                continue
            bad_in_a_row = 0
            optim.zero_grad(set_to_none=True)
            terms["loss"].backward()
            torch.nn.utils.clip_grad_norm_(student.parameters(), 0.1)
            optim.step()
            step += 1
            losses.append(float(terms["loss"].detach()))
            bar.update(1)
            last = step >= (cfg.max_steps or np.inf) or (deadline is not None and time.monotonic() >= deadline)
            if step % cfg.score_every == 0 or last:
                score = held_out_score(student, held_pairs, held_labels, cfg.stride, cfg.score_crop)
                history.append({"step": step, "loss": round(float(np.mean(losses[-cfg.score_every:])), 4),
                                "held_out_score": round(score, 3), "seconds": round(time.monotonic() - t0, 1)})
                if score < best_score:
                    best_score, best_step = score, step
                    best_state = {k: v.detach().clone() for k, v in student.state_dict().items()}
                bar.set_postfix(loss=f"{losses[-1]:.3f}", held_out=f"{score:.2f}%", best=f"{best_score:.2f}%")
            else:
                bar.set_postfix(loss=f"{losses[-1]:.3f}", best=f"{best_score:.2f}%")
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    best = copy.deepcopy(model)
    if best_state is not None:
        best.load_state_dict(best_state)
    best.eval()
    train_density = float(np.mean([labels[i].density for i in train_idx if i in labels] or [0.0]))
    return AdaptResult(best, step, time.monotonic() - t0, before, best_score, best_step, len(train_idx),
                       len(held_idx), train_density, interrupted, diverged, history,
                       {"train": cfg.train, "lr": cfg.lr, "crop": list(cfg.crop), "stride": cfg.stride})


# -- a recording --------------------------------------------------------------------------
#: Pairs of a recording kept in memory for adaptation at most (spread over the frame range).
DEFAULT_MAX_PAIRS = 24


def recording_pairs(video_dir: str | Path, frames: FrameRange = FrameRange(), max_pairs: int = DEFAULT_MAX_PAIRS,
                    layout: str | None = None, calibration: str | Path | None = None,
                    ) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[int], float]:
    """Rectified pairs of a VIDEO_DIR for adaptation: at most ``max_pairs`` of the frames in
    ``frames``, evenly spread; also their frame indices and the largest disparity of the default
    depth range (px), which bounds the classical labels' search."""
    recording = open_recording(video_dir, layout, calibration)
    if max_pairs < 1:
        raise InputError(f"--max-pairs must be >= 1, got {max_pairs}")
    selected = list(frames.indices(recording.source.frame_count))
    if not selected:
        raise InputError(f"{video_dir}: no frames in the range {frames} to adapt on")
    chosen = {selected[int(k)] for k in np.linspace(0, len(selected) - 1, min(len(selected), max_pairs)).round()}
    pairs, indices = [], []
    for frame in recording.source.frames(FrameRange(min(chosen), max(chosen) + 1)):
        if isinstance(frame, SkippedFrame) or frame.index not in chosen:
            continue
        pairs.append(recording.rectification.rectify(frame.left, frame.right))
        indices.append(frame.index)
    if not pairs:
        raise InputError(f"{video_dir}: none of the frames chosen for adaptation could be decoded")
    _, largest = disparity_range_px(recording.rectification, DEFAULT_DEPTH_RANGE_MM)
    return pairs, indices, largest


def adapt_recording(video_dir: str | Path, out: str | Path, model: str = "default", cfg: AdaptConfig = AdaptConfig(),
                    frames: FrameRange = FrameRange(), max_pairs: int = DEFAULT_MAX_PAIRS, device: str = "auto",
                    layout: str | None = None, calibration: str | Path | None = None,
                    progress: bool = True) -> AdaptResult:
    """Adapt ``model`` (``"default"`` or a checkpoint) to a recording and write the best weights
    to ``out`` (an endostereo checkpoint; its ``meta`` holds what :meth:`AdaptResult.to_dict` says)
    and ``out`` with suffix ``.json``. Nothing is written when adaptation fails before its end."""
    pairs, indices, largest = recording_pairs(video_dir, frames, max_pairs, layout, calibration)
    cfg = replace(cfg, max_disparity_px=largest)  # the recording's own depth range bounds the labels
    start = sttr.load(model, device=torch_device(device))
    result = adapt(start, pairs, cfg, progress=progress)
    meta = {"adapted_from": str(model), "video_dir": str(video_dir), "frames": indices, **result.to_dict()}
    out = Path(out)
    sttr.save(result.model, out, meta=meta)
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    return result
