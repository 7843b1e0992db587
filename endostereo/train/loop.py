"""The training loop: the paper's recipe on synthetic or folder datasets, resumable.

Loss = relative response + smooth L1 (raw and final disparity) + binary entropy (occlusion), all
weights 1; AdamW (weight decay 1e-4) with learning rate 1e-4 for the feature extractor and the
transformer and 2e-4 for the regression head (context adjustment layer and dustbin); gradient
checkpointing per attention layer where the attention maps would otherwise fill more than a
quarter of the device's memory; bfloat16 autocast where the device has bfloat16 matrix units
(AMX CPUs, CUDA; float16 also on CUDA) and float32 elsewhere; gradient clipping; asymmetric
augmentation; random crops; attention stride 3.

``train_only="cal"`` is a fine-tuning stage of our own, not the paper's: the feature extractor,
transformer and dustbin are frozen and only the context adjustment layer learns, from the two loss terms that reach it (smooth L1 on the final disparity, occlusion
entropy). A step costs about a quarter of a full one on a CPU (docs/model-card.md).

``ema`` (a decay such as 0.998) also keeps an exponential moving average of the weights, updated
after every optimiser step and saved with them; :func:`export` then writes the average. With batch 2
the weights at any one step are noisy (neighbouring checkpoints differ by ~0.4 points on
Middlebury), and the average over the last ~1 / (1 - decay) steps smooths that noise the way a
lower learning rate does, without slowing the line it averages (decay 0.998 over 1,392 steps of
the default model: 1.8 and 2.0 points better on Middlebury and Scene Flow than the weights at the
same step; docs/model-card.md, "Releases").

A run directory holds ``checkpoint_last.pt`` (model, optimiser, step, random state, average), ``log.csv``
(one line per step) and ``loss.png``; rerunning with the same directory resumes. Ctrl-C finishes
the step in progress and saves it before stopping (a second Ctrl-C stops at once).
"""
from __future__ import annotations

import csv
import json
import os
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

import endostereo.sttr as sttr
from endostereo.errors import InputError
from endostereo.matching import torch_device
from endostereo.sttr import fused_attention
from endostereo.sttr.losses import sttr_losses, sttr_metrics
from endostereo.sttr.predict import IMAGENET_MEAN, IMAGENET_STD, bfloat16_is_fast
from endostereo.sttr.runtime import keep_freed_memory
from endostereo.train.augment import AugmentConfig, augment_pair
from endostereo.synth.photos import load_photos
from endostereo.train.datasets import FromStep, training_dataset

#: The default model's configuration: smaller than the published one, which trains better per
#: hour on a CPU (see docs/model-card.md).
DEFAULT_MODEL = {"channel_dim": 64, "nheads": 4, "num_attn_layers": 4, "cal_num_blocks": 4,
                 "cal_feat_dim": 16, "cal_expansion_ratio": 2}

#: Autocast type of each explicit ``--precision`` (None: no autocast).
AUTOCAST_DTYPES: dict[str, torch.dtype | None] = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": None}


@dataclass
class TrainConfig:
    out_dir: str = "runs/default"
    model: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_MODEL))
    init: str = "none"                    # "none", "default" or a checkpoint path
    data: str = "mixed"                   # "mixed", "shapes", "synthetic" (laparoscopy) or "KIND:PATH"
    render_size: tuple[int, int] = (320, 256)
    steps: int = 1000
    batch_size: int = 2
    stride: int = 3
    lr: float = 1e-4
    lr_regression: float = 2e-4
    weight_decay: float = 1e-4
    clip_norm: float = 0.1
    precision: str = "auto"               # "auto", "bf16", "fp16" (CUDA) or "fp32"
    seed: int = 0
    distinct_samples: int | None = None   # cycle over this many samples (None: fresh data every step)
    workers: int = 1
    save_every: int = 50
    max_minutes: float | None = None      # stop (with a checkpoint) after this wall time
    device: str = "auto"
    train_only: str = "all"               # "all", or "cal": the context adjustment layer alone
    ema: float | None = None              # decay of the weights' moving average (None: as the run
                                          # folder has it, 0: keep none)
    augment: AugmentConfig = field(default_factory=AugmentConfig)


def _normalise(img: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN, device=img.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=img.device).view(1, 3, 1, 1)
    return (img - mean) / std


def build_model(cfg: TrainConfig) -> sttr.STTR:
    if cfg.init == "none":
        return sttr.build(cfg.model)
    return sttr.load(cfg.init)


TRAIN_ONLY = ("all", "cal")


def _param_groups(model: sttr.STTR, cfg: TrainConfig) -> list[tuple[list[torch.nn.Parameter], float]]:
    """(parameters, learning rate) per optimiser group; with ``train_only="cal"`` everything but
    the context adjustment layer is frozen and left out."""
    if cfg.train_only not in TRAIN_ONLY:
        raise InputError(f"train_only must be one of {TRAIN_ONLY}, got {cfg.train_only!r}")
    if cfg.train_only == "cal":
        if model.regression_head.cal is None:
            raise InputError("train_only='cal' needs a model with a context adjustment layer")
        cal = list(model.regression_head.cal.parameters())
        cal_ids = {id(p) for p in cal}
        for p in model.parameters():
            p.requires_grad_(id(p) in cal_ids)
        return [(cal, cfg.lr_regression)]
    head = list(model.regression_head.parameters())
    head_ids = {id(p) for p in head}
    return [([p for p in model.parameters() if id(p) not in head_ids], cfg.lr), (head, cfg.lr_regression)]


def _set_train_mode(model: sttr.STTR, cfg: TrainConfig) -> None:
    if cfg.train_only == "cal":
        # The frozen trunk runs as at inference (its batch normalisation has no running statistics,
        # as published, so that is the same computation): the attention goes in memory-bounded row
        # chunks and, with no gradient to keep, needs no checkpointing.
        model.eval()
        model.regression_head.cal.train()
    else:
        model.train()
        model.transformer.gradient_checkpointing = "auto"


class WeightAverage:
    """Exponential moving average of a model's floating-point state (parameters and buffers).

    ``update`` after each optimiser step: average <- decay * average + (1 - decay) * weights. It
    starts from the weights it is given (a resumed or fine-tuned run averages from there on, with no
    warm-up bias to correct). Kept in float32 on the model's device.
    """

    def __init__(self, model: torch.nn.Module, decay: float, state: dict[str, torch.Tensor] | None = None) -> None:
        if not 0.0 < decay < 1.0:
            raise InputError(f"the weight average's decay must lie in (0, 1), e.g. 0.998; got {decay}")
        self.decay = float(decay)
        own = model.state_dict()
        if state is not None and (set(state) != {k for k, v in own.items() if v.is_floating_point()}
                                  or any(state[k].shape != own[k].shape for k in state)):
            raise InputError("the saved weight average does not match the model's parameters; "
                             "resume with --ema 0 to drop it, or export --export-weights current")
        source = state if state is not None else own
        self.average = {k: source[k].detach().to(own[k].device, torch.float32).clone()
                        for k, v in own.items() if v.is_floating_point()}
        # The state dict's tensors share storage with the parameters, which the optimiser updates
        # in place: kept once here, they need not be gathered again every step.
        self._live = {k: own[k] for k in self.average}

    @torch.no_grad()
    def update(self) -> None:
        for k, avg in self.average.items():
            avg.lerp_(self._live[k].float(), 1.0 - self.decay)

    def state_dict_for(self, model: torch.nn.Module) -> dict[str, torch.Tensor]:
        """``model``'s state dict with the averaged values (integer buffers as they are)."""
        own = model.state_dict()
        return {k: (self.average[k].to(v.dtype) if k in self.average else v).detach().cpu() for k, v in own.items()}


class _StopRequest:
    """Ctrl-C while training: the first lets the step in progress finish so that it can be saved
    (the weights are only consistent between optimiser steps), a second stops at once."""

    NOTICE = b"\nendostereo train: stopping after this step to save it (Ctrl-C again to stop at once)\n"

    def __init__(self) -> None:
        self.requested = False
        self._installed = False
        self._previous = None

    def __enter__(self) -> "_StopRequest":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        os.write(2, self.NOTICE)  # not through sys.stderr: the handler may run inside one of its writes

    def __exit__(self, *exc) -> None:
        if self._installed:
            # None means a handler installed outside Python; the default is the closest to it.
            signal.signal(signal.SIGINT, self._previous if self._previous is not None else signal.default_int_handler)


def _ignore_interrupts(worker_id: int) -> None:
    # Ctrl-C reaches the loader's workers too (one process group); the main process decides when to stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def train(cfg: TrainConfig, progress: bool = True) -> dict[str, Any]:
    """Train (or resume) and return the last step's losses. Writes into ``cfg.out_dir``.

    Raises:
        KeyboardInterrupt: after Ctrl-C, once the step in progress is saved (rerun to resume).
    """
    if cfg.data in ("shapes", "mixed"):
        # Before anything is written, and in this process before loader workers fork (they share
        # the cached photos): a missing scikit-image stops the run at once.
        load_photos()
    keep_freed_memory(training=True)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(torch_device(cfg.device))
    torch.manual_seed(cfg.seed)
    ckpt_path = out / "checkpoint_last.pt"
    state = torch.load(ckpt_path, map_location="cpu", weights_only=False) if ckpt_path.exists() else None
    model = _model_from(state) if state else build_model(cfg)
    model.to(device)
    _set_train_mode(model, cfg)
    groups = _param_groups(model, cfg)
    rates = [lr for _, lr in groups]
    trainable = [p for params, _ in groups for p in params]
    optim = torch.optim.AdamW([{"params": params, "lr": lr} for params, lr in groups], weight_decay=cfg.weight_decay)
    start = 0
    gen = torch.Generator().manual_seed(cfg.seed)
    if state:
        if len(state["optimizer"]["param_groups"]) != len(groups):
            raise InputError(f"{ckpt_path} was trained with another train_only setting; resume it with that "
                             "setting or start a new run folder with --init")
        optim.load_state_dict(state["optimizer"])
        # The saved optimizer state carries the old run's learning rates; the command line must win so
        # that a resume can lower them (the paper decays its rate; we step it down for a final stretch).
        for group, lr in zip(optim.param_groups, rates):
            group["lr"], group["weight_decay"] = lr, cfg.weight_decay
        start = int(state["step"])
        gen.set_state(state["augment_rng"])
    average = None
    saved_average = state.get("ema") if state else None
    if cfg.ema != 0 and (cfg.ema is not None or saved_average is not None):
        # A resume continues the saved average (at its own decay unless cfg.ema names one, so a
        # resume without --ema does not drop it; --ema 0 does); a run that kept none starts it
        # from its weights.
        decay = cfg.ema if cfg.ema is not None else state["ema_decay"]
        average = WeightAverage(model, decay, saved_average)
    precision = resolve_precision(cfg.precision, device)
    record = asdict(cfg)
    record["precision"] = precision
    record["ema"] = average.decay if average is not None else None
    config_path = out / "config.json"
    if state and config_path.exists():
        # --init only acts on a fresh run; a resume keeps the record of what the weights started from.
        record["init"] = json.loads(config_path.read_text()).get("init", record["init"])
    config_path.write_text(json.dumps(record, indent=2, default=list))
    if start >= cfg.steps:
        return state.get("last", {})

    data = training_dataset(cfg.data, cfg.steps * cfg.batch_size, crop=cfg.augment.crop, render_size=cfg.render_size,
                            seed=cfg.seed, distinct_samples=cfg.distinct_samples)
    loader = DataLoader(data, batch_size=cfg.batch_size, sampler=FromStep(start * cfg.batch_size, len(data)),
                        num_workers=cfg.workers, persistent_workers=False,
                        worker_init_fn=_ignore_interrupts if cfg.workers > 0 else None)
    amp_dtype = AUTOCAST_DTYPES[precision]
    scaler = torch.amp.GradScaler("cuda") if precision == "fp16" and device.type == "cuda" else None
    log_path = out / "log.csv"
    _truncate_log(log_path, start)
    new_log = not log_path.exists()
    fields = ["step", "aggregated", "rr", "l1_raw", "l1", "occ_be", "epe", "px3_error", "iou", "seconds"]
    last: dict[str, Any] = {}
    with log_path.open("a", newline="") as fh, _StopRequest() as stop:
        writer = csv.DictWriter(fh, fieldnames=fields)
        if new_log:
            writer.writeheader()
        bar = tqdm(total=cfg.steps, initial=start, desc="train", unit="step", disable=not progress)
        step = start
        deadline = None if cfg.max_minutes is None else time.monotonic() + 60.0 * cfg.max_minutes
        for batch in loader:
            t0 = time.perf_counter()
            left = batch["left"].permute(0, 3, 1, 2).float().div(255).to(device)
            right = batch["right"].permute(0, 3, 1, 2).float().div(255).to(device)
            left, right = augment_pair(left, right, cfg.augment, gen)
            disp = batch["disp"].to(device)
            occ, occ_r = batch["occ_mask"].to(device), batch["occ_mask_right"].to(device)
            with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                outputs = model(_normalise(left), _normalise(right), stride=None if model.fixed_stride else cfg.stride,
                                disp=disp, occ_mask=occ, occ_mask_right=occ_r)
            losses = sttr_losses({k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v)
                                  for k, v in outputs.items()}, disp, occ)
            step += 1
            if losses is not None:  # None: a batch with nothing to learn from (no valid pixel)
                optim.zero_grad(set_to_none=True)
                if scaler:
                    scaler.scale(losses["aggregated"]).backward()
                    scaler.unscale_(optim)
                else:
                    losses["aggregated"].backward()
                torch.nn.utils.clip_grad_norm_(trainable, cfg.clip_norm)
                if scaler:
                    scaler.step(optim)
                    scaler.update()
                else:
                    optim.step()
                if average is not None:
                    average.update()
                m = sttr_metrics(outputs["disparity"].detach().float(), outputs["occlusion"].detach().float(), disp, occ)
                last = {k: float(v.detach()) for k, v in losses.items()}
                last.update(epe=m["epe"], px3_error=100.0 * m["error_px"] / max(m["total_px"], 1), iou=m["iou"],
                            seconds=time.perf_counter() - t0, step=step)
                writer.writerow({k: last.get(k) for k in fields})
                fh.flush()
                bar.set_postfix(loss=f"{last['aggregated']:.3f}", epe=f"{last['epe']:.2f}")
            bar.update(1)
            out_of_time = deadline is not None and time.monotonic() >= deadline
            last_step = step >= cfg.steps or out_of_time or stop.requested
            if step % cfg.save_every == 0 or last_step:
                _save(ckpt_path, model, optim, step, gen, last, average)
                plot_losses(log_path, out / "loss.png")
            if last_step:
                break
        bar.close()
    if stop.requested and step < cfg.steps:  # a Ctrl-C after the last step leaves a finished run
        tqdm.write(f"endostereo train: step {step} saved to {ckpt_path}; the same command resumes from it",
                   file=sys.stderr)
        raise KeyboardInterrupt
    return last


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` becomes fp32 on a CPU where the fused attention kernel runs, bf16 where the device
    otherwise multiplies bfloat16 in hardware, and fp32 elsewhere; other values pass.

    The kernel's training pass is float32 only and beats bfloat16 autocast on torch's operators
    even with AMX, and emulated bfloat16 is slower than float32 on a CPU without AMX
    (docs/benchmarks.md, "Training step time")."""
    if precision == "auto":
        if device.type == "cpu" and fused_attention.available():
            return "fp32"
        return "bf16" if bfloat16_is_fast(device) else "fp32"
    if precision not in AUTOCAST_DTYPES:
        raise InputError(f"precision must be auto or one of {', '.join(AUTOCAST_DTYPES)}, got {precision!r}")
    return precision


def _truncate_log(log_csv: Path, step: int) -> None:
    """Drop log lines after the checkpoint's step: a resumed run redoes those steps."""
    if not log_csv.exists():
        return
    rows = list(csv.DictReader(log_csv.open()))
    if rows and int(rows[-1]["step"]) > step:
        fields = list(rows[0].keys())
        with log_csv.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=fields)
            writer.writeheader()
            writer.writerows(r for r in rows if int(r["step"]) <= step)


def _model_from(state: dict) -> sttr.STTR:
    """The network saved in a training state (``checkpoint_last.pt``)."""
    model = sttr.STTR(sttr.SttrConfig.from_dict(state["model"]["config"]))
    model.load_state_dict(state["model"]["state_dict"])
    return model


def _save(path: Path, model: sttr.STTR, optim, step: int, gen: torch.Generator, last: dict,
          average: WeightAverage | None = None) -> None:
    blob = {
        "model": {"config": model.config.to_dict(), "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}},
        "optimizer": optim.state_dict(),
        "step": step,
        "augment_rng": gen.get_state(),
        "last": last,
    }
    if average is not None:
        blob["ema"] = {k: v.detach().cpu() for k, v in average.average.items()}
        blob["ema_decay"] = average.decay
    tmp = path.with_suffix(".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)


def export(run_dir: str | Path, dest: str | Path, meta: dict | None = None, weights: str = "auto") -> Path:
    """Write the run's weights as an endostereo checkpoint (e.g. the shipped default).

    ``weights``: "auto" (the moving average where the run keeps one, else the current weights),
    "average" or "current"."""
    if weights not in ("auto", "average", "current"):
        raise InputError(f"weights must be auto, average or current, got {weights!r}")
    path = Path(run_dir) / "checkpoint_last.pt"
    if not path.exists():
        raise InputError(f"{path} does not exist: RUN_DIR must be a run folder of endostereo train")
    state = torch.load(path, map_location="cpu", weights_only=False)
    if weights == "average" and "ema" not in state:
        raise InputError(f"{path} keeps no weight average: train with --ema to keep one")
    model = _model_from(state)
    info = {"steps": state["step"], "last": state.get("last", {})}
    if "ema" in state and weights != "current":
        average = WeightAverage(model, state["ema_decay"], state["ema"])
        model.load_state_dict(average.state_dict_for(model))
        info["weights"] = f"moving average, decay {state['ema_decay']:g}"
    return sttr.save(model, dest, meta={**info, **(meta or {})})


def plot_losses(log_csv: Path, png: Path) -> Path | None:
    """Loss curves (aggregated and each term, smoothed) and EPE over steps, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(log_csv.open()))
    if not rows:
        return None
    steps = np.array([int(r["step"]) for r in rows])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    k = max(1, len(rows) // 50)
    smooth = lambda v: np.convolve(v, np.ones(k) / k, mode="valid")  # noqa: E731
    for key in ("aggregated", "rr", "l1_raw", "l1", "occ_be"):
        vals = np.array([float(r[key]) for r in rows])
        axes[0].plot(steps[k - 1:], smooth(vals), label=key)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title("training losses")
    axes[0].legend()
    axes[1].plot(steps[k - 1:], smooth(np.array([float(r["epe"]) for r in rows])), label="EPE (px)")
    axes[1].plot(steps[k - 1:], smooth(np.array([float(r["px3_error"]) for r in rows])) / 100, label="3 px error (fraction)")
    axes[1].set_xlabel("step")
    axes[1].set_title("training metrics (crops)")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return png
