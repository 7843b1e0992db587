"""Speed and memory measurements of STTR inference and training steps (used by ``endostereo bench``)."""
from __future__ import annotations

import resource
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

import endostereo.sttr as sttr
from endostereo.sttr.losses import sttr_losses
from endostereo.sttr.model import DEFAULT_ROW_BUDGET_MB
from endostereo.sttr.predict import normalise


@dataclass(frozen=True)
class SttrBenchResult:
    size: tuple[int, int]
    stride: int
    mode: str
    device: str
    threads: int
    seconds_per_frame: float
    peak_rss_gb: float
    runs: int
    peak_gpu_gb: float = 0.0   # CUDA: the most memory torch allocated on the GPU

    def to_dict(self) -> dict:
        return asdict(self)


def peak_rss_gb() -> float:
    """Peak resident memory of this process so far, GB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def peak_gpu_gb(device: str) -> float:
    """The most memory torch has allocated on a CUDA device so far, GB (0 for the CPU)."""
    return torch.cuda.max_memory_allocated(device) / 1e9 if device.startswith("cuda") else 0.0


def synchronize(device: str | torch.device) -> None:
    """Wait for the device's queued work (CUDA runs asynchronously; a no-op on the CPU), so a
    clock read afterwards times it."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def random_stereo_pair(size: tuple[int, int], seed: int = 0, shift_px: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """H x W x 3 uint8 random image and its copy shifted ``shift_px`` left (the right view), size (W, H)."""
    w, h = size
    left = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    return left, np.roll(left, -shift_px, axis=1)


def bench_sttr(size: tuple[int, int] = (640, 512), stride: int = 3, mode: str = "exact", runs: int = 1,
               model: str | dict | None = None, device: str = "cpu", row_budget_mb: float = DEFAULT_ROW_BUDGET_MB,
               seed: int = 0) -> SttrBenchResult:
    """Time ``predict`` on a random textured pair (the network's cost does not depend on content).

    Args:
        size: (width, height) px.
        model: None for the published configuration with random weights, a config dict, or a
            checkpoint path / "default".
        runs: timed runs after one warm-up run; the median is reported.
    """
    torch.manual_seed(seed)
    if isinstance(model, str):
        net = sttr.load(model, device=device)
    else:
        net = sttr.build(model or {}).to(device).eval()
    w, h = size
    left, right = random_stereo_pair(size, seed)
    sttr.predict(net, left, right, stride=stride, mode=mode, row_budget_mb=row_budget_mb)  # warm-up
    times = []
    for _ in range(max(1, runs)):
        synchronize(device)
        t0 = time.perf_counter()
        sttr.predict(net, left, right, stride=stride, mode=mode, row_budget_mb=row_budget_mb)
        synchronize(device)
        times.append(time.perf_counter() - t0)
    return SttrBenchResult((w, h), stride, mode, device, torch.get_num_threads(), float(np.median(times)),
                           peak_rss_gb(), len(times), peak_gpu_gb(device))


@dataclass(frozen=True)
class SttrTrainStepResult:
    size: tuple[int, int]
    batch: int
    stride: int
    precision: str
    checkpointing: bool    # whether the step recomputed its attention layers in backward
    device: str
    threads: int
    seconds_per_step: float
    peak_rss_gb: float
    runs: int
    peak_gpu_gb: float = 0.0   # CUDA: the most memory torch allocated on the GPU

    def to_dict(self) -> dict:
        return asdict(self)


def synthetic_training_batch(size: tuple[int, int], batch: int, disparity_px: int = 16, seed: int = 0
                             ) -> dict[str, torch.Tensor]:
    """A labelled batch for timing: :func:`random_stereo_pair` pairs shifted by ``disparity_px``,
    constant ground truth and the occlusion masks that shift implies.

    Returns ``left``/``right`` (B x 3 x H x W, normalised as ``predict`` does), ``disp``
    (B x H x W px; 0 where occluded), ``occ_mask`` and ``occ_mask_right`` (B x H x W bool)."""
    w, h = size
    cpu = torch.device("cpu")
    pairs = [random_stereo_pair(size, seed + i, disparity_px) for i in range(batch)]
    left = torch.cat([normalise(pair[0], cpu) for pair in pairs])
    right = torch.cat([normalise(pair[1], cpu) for pair in pairs])
    x = torch.arange(w).expand(batch, h, w)
    occ = x < disparity_px               # left pixels whose match lies left of the right image
    occ_right = x >= w - disparity_px    # right pixels no left pixel sees
    disp = torch.full((batch, h, w), float(disparity_px))
    disp[occ] = 0.0
    return {"left": left, "right": right, "disp": disp, "occ_mask": occ, "occ_mask_right": occ_right}


def bench_sttr_train_step(size: tuple[int, int] = (512, 128), batch: int = 2, stride: int = 3, runs: int = 3,
                          model: str | dict | None = None, precision: str = "exact", checkpointing: bool | str = "auto",
                          device: str = "cpu", seed: int = 0) -> SttrTrainStepResult:
    """Time one training step: forward with ground truth, the paper's losses, backward.

    The optimiser's update is left out (it costs the same for any implementation of the same
    network). ``precision`` "exact" is float32, "fast" bfloat16 autocast, as ``endostereo train``
    uses them (``--precision fp32`` / ``bf16``); ``checkpointing`` True recomputes each attention layer in the
    backward pass instead of keeping its activations, "auto" does so only where they would not
    fit (what ``endostereo train`` does: :meth:`endostereo.sttr.transformer.Transformer.checkpoints`).

    Args:
        size: crop (width, height) px.
        model: None for the published configuration with random weights, a config dict, or a
            checkpoint path / "default".
        runs: timed steps after one warm-up step; the median is reported.
    """
    if precision not in ("exact", "fast"):
        raise ValueError(f"precision must be 'exact' or 'fast', got {precision!r}")
    torch.manual_seed(seed)
    net = sttr.load(model, device=device) if isinstance(model, str) else sttr.build(model or {}).to(device)
    net.train()
    net.transformer.gradient_checkpointing = checkpointing
    data = {k: v.to(device) for k, v in synthetic_training_batch(size, batch, seed=seed).items()}
    dev_type = torch.device(device).type
    amp_dtype = torch.bfloat16 if precision == "fast" else None
    if dev_type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    def step() -> float:
        synchronize(device)
        t0 = time.perf_counter()
        with torch.autocast(dev_type, dtype=amp_dtype, enabled=amp_dtype is not None):
            out = net(data["left"], data["right"], stride=stride, disp=data["disp"], occ_mask=data["occ_mask"],
                      occ_mask_right=data["occ_mask_right"])
        out = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in out.items()}
        losses = sttr_losses(out, data["disp"], data["occ_mask"])
        net.zero_grad(set_to_none=True)
        losses["aggregated"].backward()
        synchronize(device)
        return time.perf_counter() - t0

    step()  # warm-up
    times = [step() for _ in range(max(1, runs))]
    rows_sampled, cols_sampled = (len(i) for i in net.sampled_indices(size[1], size[0], net.fixed_stride or stride))
    recomputed = net.transformer.checkpoints(batch * rows_sampled, cols_sampled, torch.device(device))
    return SttrTrainStepResult(tuple(size), batch, stride, precision, recomputed, device, torch.get_num_threads(),
                               float(np.median(times)), peak_rss_gb(), len(times), peak_gpu_gb(device))
