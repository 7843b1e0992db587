"""Speed and memory measurements of STTR inference (used by ``endostereo bench``)."""
from __future__ import annotations

import resource
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

import endostereo.sttr as sttr
from endostereo.sttr.model import DEFAULT_ROW_BUDGET_MB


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

    def to_dict(self) -> dict:
        return asdict(self)


def peak_rss_gb() -> float:
    """Peak resident memory of this process so far, GB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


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
    rng = np.random.default_rng(seed)
    w, h = size
    left = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    right = np.roll(left, -8, axis=1)
    sttr.predict(net, left, right, stride=stride, mode=mode, row_budget_mb=row_budget_mb)  # warm-up
    times = []
    for _ in range(max(1, runs)):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        sttr.predict(net, left, right, stride=stride, mode=mode, row_budget_mb=row_budget_mb)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return SttrBenchResult((w, h), stride, mode, device, torch.get_num_threads(), float(np.median(times)),
                           peak_rss_gb(), len(times))
