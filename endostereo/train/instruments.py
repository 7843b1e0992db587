"""Training the instrument segmenter on synthetic laparoscopy frames (docs/instruments.md).

Frames come from :mod:`endostereo.synth` scenes (random rigs, tissue, 0-3 graspers, smoke, blur,
specular highlights), rendered once into an in-memory set. Every training image is then altered
strongly (colour, exposure, gamma, noise, blur, JPEG, flips, scale) so the network keys on what
makes an instrument, not on one renderer's colours. Evaluation uses other seeds than training
(the world seeds of training are ``(seed, scene)`` pairs; ``endostereo synth`` uses single ints).
"""
from __future__ import annotations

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
from endostereo.instruments.segmenter import NETWORK_WIDTH_PX, save_segmenter
from endostereo.synth.materials import INSTRUMENT_MATERIALS
from endostereo.synth.sensor import Effects
from endostereo.synth.world import build_world

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameSet:
    """Rendered frames: ``images`` N x H x W x 3 uint8 RGB, ``masks`` N x H x W bool (instrument)."""

    images: np.ndarray
    masks: np.ndarray


def render_frames(seed: int, scenes: int, per_scene: int = 8, size: tuple[int, int] = (320, 256),
                  progress: bool = True, moving: bool = False) -> FrameSet:
    """Rectified left views of ``scenes`` synthetic scenes, ``per_scene`` instants each.

    Scene k is world ``(seed, k)`` with 0-3 instruments (none in one scene of ten), random smoke,
    defocus and highlight strength; instants are spread over 0-10 s, so instruments are seen
    entering, wobbling and opening their jaws. ``moving``: instruments work through their
    enter / sweep / grasp / retract cycle over breathing tissue (1-6 mm), so they are also seen
    half out of view and pressing into the tissue.
    """
    images, masks = [], []
    for k in tqdm(range(scenes), desc="render", unit="scene", disable=not progress):
        rng = np.random.default_rng([seed, k, 7])
        n_instruments = 0 if rng.random() < 0.1 else int(rng.integers(1, 4))
        effects = Effects(specular=float(rng.uniform(0.3, 1.8)),
                          smoke=float(rng.uniform(0.1, 0.5)) if rng.random() < 0.2 else 0.0,
                          blur_px=float(rng.uniform(0.3, 1.5)) if rng.random() < 0.25 else 0.0)
        motion = {"deform_mm": float(rng.uniform(1.0, 6.0)), "instrument_motion": True} if moving else {}
        world = build_world((seed, k), size, "handheld", effects, instruments=n_instruments, **motion)
        times = rng.uniform(0.0, 10.0, per_scene)
        poses = world.poses(times)
        for j, (t, pose) in enumerate(zip(times, poses)):
            world.renderer.at(float(t))
            hits = world.renderer.cast("rect_left", pose)
            image = world.renderer.image(hits, pose, np.random.default_rng([seed, k, 8, j]))[0]
            images.append(image)
            masks.append(np.isin(hits.hits.material, INSTRUMENT_MATERIALS).reshape(size[1], size[0]))
    return FrameSet(np.stack(images), np.stack(masks))


# -- augmentation ---------------------------------------------------------------------------------
def _geometric(rng: np.random.Generator, image: np.ndarray, mask: np.ndarray,
               size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Random scale (0.7-2.5: up to the close-ups of a shaft passing near the scope), crop or pad
    back to ``size``, flips."""
    w, h = size
    scale = float(np.exp(rng.uniform(np.log(0.7), np.log(2.5))))
    sw, sh = max(8, int(round(image.shape[1] * scale))), max(8, int(round(image.shape[0] * scale)))
    image = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    mask = cv2.resize(mask.astype(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST)
    if sw < w or sh < h:  # pad with the image's own border, as a wider view would continue it
        image = cv2.copyMakeBorder(image, 0, max(0, h - sh), 0, max(0, w - sw), cv2.BORDER_REFLECT)
        mask = cv2.copyMakeBorder(mask, 0, max(0, h - sh), 0, max(0, w - sw), cv2.BORDER_REFLECT)
    y0 = int(rng.integers(0, image.shape[0] - h + 1))
    x0 = int(rng.integers(0, image.shape[1] - w + 1))
    image, mask = image[y0:y0 + h, x0:x0 + w], mask[y0:y0 + h, x0:x0 + w]
    if rng.random() < 0.5:
        image, mask = image[:, ::-1], mask[:, ::-1]
    if rng.random() < 0.3:
        image, mask = image[::-1], mask[::-1]
    return np.ascontiguousarray(image), np.ascontiguousarray(mask > 0)


def _photometric(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """Exposure, contrast, white balance, saturation, hue, gamma, blur, noise and JPEG, all random."""
    x = image.astype(np.float32) / 255.0
    x = x * rng.uniform(0.5, 1.6) * rng.uniform(0.8, 1.25, 3).astype(np.float32)
    grey = x.mean(axis=2, keepdims=True)
    x = grey + rng.uniform(0.5, 1.5) * (x - grey)  # saturation
    angle = np.deg2rad(rng.uniform(-25, 25))  # hue: rotate the chroma plane (YIQ)
    yiq = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], np.float32)
    rot = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]], np.float32)
    x = x @ (np.linalg.inv(yiq) @ rot @ yiq).T.astype(np.float32)
    mean = x.mean()
    x = mean + rng.uniform(0.7, 1.3) * (x - mean)  # contrast
    x = np.clip(x, 0.0, 1.0) ** rng.uniform(0.6, 1.6)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.5, 2.0)))
    x = x + rng.normal(0.0, rng.uniform(0.0, 0.04), x.shape).astype(np.float32)
    out = np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
    if rng.random() < 0.5:
        ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 96))])
        out = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if ok else out
    return out


def augmented_batch(frames: FrameSet, indices: np.ndarray, rng: np.random.Generator,
                    size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(N x 3 x H x W float images in [0, 1], N x 1 x H x W float masks) of the frames at ``indices``."""
    images, masks = [], []
    for i in indices:
        image, mask = _geometric(rng, frames.images[i], frames.masks[i], size)
        images.append(_photometric(rng, image))
        masks.append(mask)
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 255.0
    y = torch.from_numpy(np.stack(masks)).float()[:, None]
    return x, y


# -- training -------------------------------------------------------------------------------------
def segmentation_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy plus soft Dice (the Dice term keeps thin shafts from being ignored)."""
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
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

    def __post_init__(self) -> None:
        for name in ("scenes", "per_scene", "val_scenes", "steps", "batch_size"):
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
        if not self.lr > 0:
            raise InputError(f"--lr must be positive, got {self.lr}")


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


def concatenate(*sets: FrameSet) -> FrameSet:
    return FrameSet(np.concatenate([s.images for s in sets]), np.concatenate([s.masks for s in sets]))


def train_segmenter(out: str | Path, config: SegmenterTraining = SegmenterTraining(),
                    frames: FrameSet | None = None, val: FrameSet | None = None, progress: bool = True) -> dict:
    """Render the data (unless given), train, and save the weights with the best validation IoU.

    Returns:
        {"best_iou", "best_step", "steps", "seconds", "out"}.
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
    if frames is None:
        frames = concatenate(render_frames(config.seed, config.scenes, config.per_scene, config.size, progress),
                             render_frames(config.seed + 2, config.moving_scenes, config.per_scene, config.size,
                                           progress, moving=True))
    if val is None:
        val = concatenate(render_frames(config.seed + 1, config.val_scenes, 4, config.size, progress),
                          render_frames(config.seed + 3, config.val_moving_scenes, 4, config.size, progress, moving=True))
    net = InstrumentNet()
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(s, config.steps) / config.steps)))
    best = {"iou": -1.0, "step": 0}
    started = time.perf_counter()
    bar = tqdm(range(config.steps), desc="train-instruments", unit="step", disable=not progress)
    for step in bar:
        x, y = augmented_batch(frames, rng.integers(0, len(frames.images), config.batch_size), rng, config.crop)
        loss = segmentation_loss(net(x), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % 250 == 0 or step + 1 == config.steps:
            score = validation_iou(net, val)
            if score > best["iou"]:
                best = {"iou": score, "step": step + 1}
                save_segmenter(net, out, {"trained": {**config.__dict__, "size": list(config.size), "crop": list(config.crop), "step": step + 1},
                                          "validation": {"iou": round(score, 4), "frames": len(val.images)}})
            bar.set_postfix(loss=f"{loss.item():.3f}", val_iou=f"{score:.3f}", best=f"{best['iou']:.3f}")
    return {"best_iou": best["iou"], "best_step": best["step"], "steps": config.steps,
            "seconds": round(time.perf_counter() - started, 1), "out": str(out), "network_width_px": NETWORK_WIDTH_PX}
