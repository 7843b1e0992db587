"""Training the instrument segmenter on synthetic laparoscopy frames, and optionally on labelled
real frames as well (docs/instruments.md).

Frames come from :mod:`endostereo.synth` scenes (random rigs, tissue, 0-3 instruments of the
chosen style, smoke, blur, specular highlights), rendered once into an in-memory set. Every training
image is then altered strongly (colour, exposure, gamma, noise, blur, JPEG, flips, scale; optionally
what real surgical footage adds: pale tissue, glints, blood, motion blur) so the network keys on what
makes an instrument, not on one renderer's colours. The step kept is chosen on synthetic validation
frames, or on those and the tuning half of labelled real frames. Evaluation uses other seeds than training
(the world seeds of training are ``(seed, scene)`` pairs; ``endostereo synth`` uses single ints).
"""
from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from endostereo.errors import InputError
from endostereo.instruments.network import InstrumentNet
from endostereo.instruments.real_labels import DEFAULT_LABELS, LabelledFrame, read_labelled_frames
from endostereo.instruments.segmenter import NETWORK_WIDTH_PX, InstrumentSegmenter, network_size, save_segmenter
from endostereo.synth.endowrist import INSTRUMENT_STYLES
from endostereo.synth.materials import INSTRUMENT_MATERIALS
from endostereo.synth.sensor import Effects
from endostereo.synth.world import build_world
from endostereo.train.instrument_augment import augmented_batch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameSet:
    """Training frames: ``images`` N x H x W x 3 uint8 RGB, ``masks`` N x H x W bool (instrument),
    ``ignore`` N x H x W bool (pixels a label leaves undecided, which no loss sees) or None (none)."""

    images: np.ndarray
    masks: np.ndarray
    ignore: np.ndarray | None = None


def render_frames(seed: int, scenes: int, per_scene: int = 8, size: tuple[int, int] = (320, 256),
                  progress: bool = True, moving: bool = False, instrument_style: str = "grasper") -> FrameSet:
    """Rectified left views of ``scenes`` synthetic scenes, ``per_scene`` instants each.

    Scene k is world ``(seed, k)`` with 0-3 instruments (none in one scene of ten), random smoke,
    defocus and highlight strength; instants are spread over 0-10 s, so instruments are seen
    entering, wobbling and opening their jaws. ``moving``: instruments work through their
    enter / sweep / grasp / retract cycle over breathing tissue (1-6 mm), so they are also seen
    half out of view and pressing into the tissue. ``instrument_style``: how the tools look
    (:data:`endostereo.synth.endowrist.INSTRUMENT_STYLES`).
    """
    images, masks = [], []
    for k in tqdm(range(scenes), desc="render", unit="scene", disable=not progress):
        rng = np.random.default_rng([seed, k, 7])
        n_instruments = 0 if rng.random() < 0.1 else int(rng.integers(1, 4))
        effects = Effects(specular=float(rng.uniform(0.3, 1.8)),
                          smoke=float(rng.uniform(0.1, 0.5)) if rng.random() < 0.2 else 0.0,
                          blur_px=float(rng.uniform(0.3, 1.5)) if rng.random() < 0.25 else 0.0)
        motion = {"deform_mm": float(rng.uniform(1.0, 6.0)), "instrument_motion": True} if moving else {}
        world = build_world((seed, k), size, "handheld", effects, instruments=n_instruments,
                            instrument_style=instrument_style, **motion)
        times = rng.uniform(0.0, 10.0, per_scene)
        poses = world.poses(times)
        for j, (t, pose) in enumerate(zip(times, poses)):
            world.renderer.at(float(t))
            hits = world.renderer.cast("rect_left", pose)
            image = world.renderer.image(hits, pose, np.random.default_rng([seed, k, 8, j]))[0]
            images.append(image)
            masks.append(np.isin(hits.hits.material, INSTRUMENT_MATERIALS).reshape(size[1], size[0]))
    return FrameSet(np.stack(images), np.stack(masks))


def real_training_frames(folder: str | Path, labels: str | Path, split: str) -> FrameSet:
    """Labelled real frames (:func:`~endostereo.instruments.real_labels.read_labelled_frames`,
    ``split`` "tuning" or "all") at the size the segmenter resizes them to
    (:func:`~endostereo.instruments.segmenter.network_size`); a pixel is instrument (or ignored)
    where more than half of what it covers is."""
    frames = read_labelled_frames(folder, labels, only=split)
    images, masks, ignore = [], [], []
    for frame in frames:
        size = network_size((frame.rgb.shape[1], frame.rgb.shape[0]))
        images.append(cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA))
        for labels_out, full in ((masks, frame.truth), (ignore, frame.ignore)):
            labels_out.append(cv2.resize(full.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5)
    return FrameSet(np.stack(images), np.stack(masks), np.stack(ignore))


# -- training -------------------------------------------------------------------------------------
def segmentation_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Binary cross-entropy plus soft Dice (the Dice term keeps thin shafts from being ignored),
    both over the pixels where ``weight`` (N x 1 x H x W, 0 or 1; None: everywhere) is 1."""
    if weight is None:
        weight = torch.ones_like(target)
    bce = (F.binary_cross_entropy_with_logits(logits, target, reduction="none") * weight).sum() / weight.sum().clamp_min(1.0)
    p = torch.sigmoid(logits) * weight
    target = target * weight
    inter = (p * target).sum(dim=(1, 2, 3))
    dice = 1.0 - (2.0 * inter + 1.0) / (p.sum(dim=(1, 2, 3)) + target.sum(dim=(1, 2, 3)) + 1.0)
    return bce + dice.mean()


def iou(predicted: np.ndarray, truth: np.ndarray) -> float:
    """Intersection over union of two bool masks (1.0 when both are empty)."""
    union = np.logical_or(predicted, truth).sum()
    return 1.0 if union == 0 else float(np.logical_and(predicted, truth).sum() / union)


@dataclass(frozen=True)
class SegmenterTraining:
    """How the shipped segmenter is trained (``endostereo train-instruments``).

    Attributes:
        seed: world seeds are (seed, scene) for training, (seed + 1, scene) for validation, and
            (seed + 2, scene) / (seed + 3, scene) for the moving scenes of each.
        scenes, per_scene: training scenes and frames per scene.
        moving_scenes: further training scenes with working instruments over breathing tissue.
        val_scenes, val_moving_scenes: validation scenes, still and moving (4 frames each).
        size: render size, px: the network's input size for 5:4 frames (``NETWORK_WIDTH_PX`` wide).
        crop: training crop, px (the network is fully convolutional; validation runs on whole frames).
        steps, batch_size, lr: optimisation (AdamW, cosine decay to 5 % of ``lr``).
        instrument_style: how the rendered tools look (training and synthetic validation worlds).
        surgical: strength of the real-footage changes of :func:`_surgical` (0: none).
        init: weights to start from (a segmenter checkpoint); None: random.
        real_frames: folder of the labelled real frames; when given, the step kept is the one with
            the best sum of the pooled IoU on their tuning half
            (:func:`~endostereo.instruments.real_labels.tuning_half`) and the synthetic validation IoU.
        real_labels: their labels file.
        real_train: folder of labelled real frames to train on as well (a share ``real_share`` of
            the samples), e.g. frames of one's own rig; None: synthetic frames only.
        real_train_labels: their labels file (the project's by default).
        real_train_split: "tuning" (the tuning half of those labels, so the other half stays a
            test) or "all".
        real_share: probability that a training sample is a real frame (with ``real_train``).
        val_every: steps between validations (and the last step).
        ema: decay per step of an exponential moving average of the weights, which is what is
            validated and saved (0: the weights themselves).
    """

    seed: int = 7000
    scenes: int = 300
    per_scene: int = 8
    moving_scenes: int = 120
    val_scenes: int = 24
    val_moving_scenes: int = 12
    size: tuple[int, int] = (320, 256)
    crop: tuple[int, int] = (256, 192)
    steps: int = 4000
    batch_size: int = 8
    lr: float = 3e-3
    instrument_style: str = "grasper"
    surgical: float = 0.0
    init: str | None = None
    real_frames: str | None = None
    real_labels: str = str(DEFAULT_LABELS)
    val_every: int = 250
    ema: float = 0.0
    real_train: str | None = None
    real_train_labels: str = str(DEFAULT_LABELS)
    real_train_split: str = "tuning"
    real_share: float = 0.25

    def __post_init__(self) -> None:
        if self.instrument_style not in INSTRUMENT_STYLES:
            raise InputError(f"--instrument-style must be one of {', '.join(INSTRUMENT_STYLES)}, got {self.instrument_style!r}")
        if not 0 <= self.surgical <= 2:
            raise InputError(f"--surgical must be in [0, 2] (0: no real-footage augmentation), got {self.surgical:g}")
        if self.init is not None and not Path(self.init).is_file():
            raise InputError(f"--init {self.init}: no such weights file (a checkpoint of train-instruments)")
        if self.real_frames is not None and not Path(self.real_frames).is_dir():
            raise InputError(f"--real-frames {self.real_frames}: not a folder (the labelled real frames)")
        if self.real_train is not None:
            self._check_real_training()
        for name in ("scenes", "per_scene", "val_scenes", "steps", "batch_size", "val_every"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        for name in ("moving_scenes", "val_moving_scenes"):
            if getattr(self, name) < 0:
                raise InputError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        if self.size[0] != NETWORK_WIDTH_PX:
            raise InputError(f"--size must be {NETWORK_WIDTH_PX} px wide, the width the segmenter resizes every "
                             f"frame to, got {self.size[0]}x{self.size[1]}")
        if self.crop[0] > self.size[0] or self.crop[1] > self.size[1]:
            raise InputError(f"--crop {self.crop[0]}x{self.crop[1]} is larger than --size {self.size[0]}x{self.size[1]}")
        if not 0 <= self.ema < 1:
            raise InputError(f"--ema must be in [0, 1) (0: no averaging), got {self.ema:g}")
        if not self.lr > 0:
            raise InputError(f"--lr must be positive, got {self.lr}")

    def _check_real_training(self) -> None:
        """The ``real_train`` settings (they mean nothing without it)."""
        if not Path(self.real_train).is_dir():
            raise InputError(f"--real-train {self.real_train}: not a folder (labelled real frames to train on)")
        if self.real_train_split not in ("tuning", "all"):
            raise InputError(f"--real-train-split must be tuning or all, got {self.real_train_split!r}")
        if not 0 < self.real_share <= 1:
            raise InputError(f"--real-share must be in (0, 1], got {self.real_share:g}")
        if (self.real_frames is not None and Path(self.real_train).resolve() == Path(self.real_frames).resolve()
                and Path(self.real_train_labels).resolve() == Path(self.real_labels).resolve()):
            raise InputError("--real-frames would choose the step on the frames --real-train trains on; leave "
                             "--real-frames out (the step is then chosen on the synthetic validation frames) or "
                             "give it other labelled frames")


def validation_iou(net: InstrumentNet, frames: FrameSet) -> float:
    """IoU pooled over the frames (intersections over unions, summed): a frame without
    instruments then weighs by its false positives, not as a whole 0 or 1."""
    net.eval()
    inter = union = 0
    with torch.inference_mode():
        for image, mask in zip(frames.images, frames.masks):
            x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
            predicted = net(x)[0, 0].numpy() > 0
            inter += int(np.count_nonzero(predicted & mask))
            union += int(np.count_nonzero(predicted | mask))
    net.train()
    return 1.0 if union == 0 else inter / union


#: What the kept step is chosen on, without and with the labelled real frames.
SELECTED_ON = ("synthetic validation IoU", "real tuning half IoU + synthetic validation IoU")


def real_iou(net: InstrumentNet, frames: list[LabelledFrame]) -> float:
    """IoU pooled over labelled real frames of the network's masks as the segmenter gives them
    (full-size frames, its border rule, no prior), ignore regions left out."""
    segmenter = InstrumentSegmenter(copy.deepcopy(net), prior="none")
    inter = union = 0
    for frame in frames:
        mask = segmenter.segment(frame.rgb) & ~frame.ignore
        truth = frame.truth & ~frame.ignore
        inter += int(np.count_nonzero(mask & truth))
        union += int(np.count_nonzero(mask | truth))
    return 1.0 if union == 0 else inter / union


def concatenate(*sets: FrameSet) -> FrameSet:
    return FrameSet(np.concatenate([s.images for s in sets]), np.concatenate([s.masks for s in sets]))


def train_segmenter(out: str | Path, config: SegmenterTraining = SegmenterTraining(),
                    frames: FrameSet | None = None, val: FrameSet | None = None, progress: bool = True) -> dict:
    """Render the data (unless given), train, and save the weights with the best validation IoU.

    The step kept is the one with the best synthetic validation IoU, or with ``config.real_frames``
    the best sum of that and the IoU on the real tuning half; both are logged.

    Returns:
        {"best_iou", "best_step", "selected_on", "steps", "seconds", "out", ...}.
    """
    out = Path(out)
    try:  # an unwritable --out fails now, not after the rendering
        out.parent.mkdir(parents=True, exist_ok=True)
        probe = out.with_name(f".{out.name}.probe")
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write there ({exc})") from exc
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    started_all = time.perf_counter()
    real = None if config.real_frames is None else read_labelled_frames(config.real_frames, config.real_labels,
                                                                         only="tuning")
    real_train = None if config.real_train is None else real_training_frames(
        config.real_train, config.real_train_labels, config.real_train_split)
    style = config.instrument_style
    if frames is None:
        frames = concatenate(render_frames(config.seed, config.scenes, config.per_scene, config.size, progress,
                                           instrument_style=style),
                             render_frames(config.seed + 2, config.moving_scenes, config.per_scene, config.size,
                                           progress, moving=True, instrument_style=style))
    if val is None:
        val = concatenate(render_frames(config.seed + 1, config.val_scenes, 4, config.size, progress,
                                        instrument_style=style),
                          render_frames(config.seed + 3, config.val_moving_scenes, 4, config.size, progress,
                                        moving=True, instrument_style=style))
    rendered_s = round(time.perf_counter() - started_all, 1)
    net = InstrumentNet()
    if config.init is not None:
        net.load_state_dict(InstrumentSegmenter.load(config.init).net.state_dict())
        net = net.to(memory_format=torch.contiguous_format)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(s, config.steps) / config.steps)))
    kept = copy.deepcopy(net) if config.ema > 0 else net
    best = {"iou": -1.0, "step": 0}
    history = []
    started = time.perf_counter()
    bar = tqdm(range(config.steps), desc="train-instruments", unit="step", disable=not progress)
    for step in bar:
        x, y, w = augmented_batch(frames, rng.integers(0, len(frames.images), config.batch_size), rng, config.crop,
                                  config.surgical, real_train, config.real_share)
        loss = segmentation_loss(net(x), y, w)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if kept is not net:
            with torch.no_grad():
                for average, current in zip(kept.state_dict().values(), net.state_dict().values()):
                    if average.dtype.is_floating_point:
                        average.mul_(config.ema).add_(current, alpha=1.0 - config.ema)
                    else:
                        average.copy_(current)
        if (step + 1) % config.val_every == 0 or step + 1 == config.steps:
            synthetic = validation_iou(kept, val)
            tuning = None if real is None else real_iou(kept, real)
            net.train()
            # The real half alone (11 frames) is noisy and blind to false positives on synthetic
            # tissue: a step it alone picked lost half the moving recordings' IoU.
            score = synthetic if tuning is None else tuning + synthetic
            history.append({"step": step + 1, "synthetic_iou": round(synthetic, 4),
                            "real_tuning_iou": None if tuning is None else round(tuning, 4)})
            log.info("step %d: synthetic validation IoU %.4f, real tuning IoU %s", step + 1, synthetic, tuning)
            if score > best["iou"]:
                best = {"iou": score, "step": step + 1}
                validation = {"iou": round(score, 4), "selected_on": SELECTED_ON[real is not None],
                              "frames": len(val.images) if real is None else len(real),
                              "synthetic_iou": round(synthetic, 4), "synthetic_frames": len(val.images)}
                save_segmenter(kept, out, {"trained": {**config.__dict__, "size": list(config.size),
                                                      "crop": list(config.crop), "step": step + 1},
                                          "validation": validation})
            bar.set_postfix(loss=f"{loss.item():.3f}", val=f"{score:.3f}", best=f"{best['iou']:.3f}")
    return {"best_iou": best["iou"], "best_step": best["step"],
            "selected_on": SELECTED_ON[real is not None], "steps": config.steps,
            "render_seconds": rendered_s, "seconds": round(time.perf_counter() - started, 1), "out": str(out),
            "network_width_px": NETWORK_WIDTH_PX, "history": history,
            "real_training_frames": 0 if real_train is None else len(real_train.images)}
