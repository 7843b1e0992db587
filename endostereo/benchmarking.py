"""Speed and memory measurements of STTR inference and training steps (used by ``endostereo bench``),
and the results files every benchmark writes (``benchmarks/results/NAME.json``, from which
``benchmarks/build_docs.py`` generates docs/benchmarks.md)."""
from __future__ import annotations

import io
import json
import math
import os
import platform
import re
import resource
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Callable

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


# Results: each benchmark's figures in one file, benchmarks/results/NAME.json, with the machine,
# CPU, command and date that produced them. docs/benchmarks.md is generated from these files.

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "benchmarks" / "results"
#: CPU flags that change which kernels run (and so how fast): /proc/cpuinfo's spelling.
FLAGS_OF_NOTE = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16",
                 "amx_int8")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_NUMBER = re.compile(r"[-+]?\d+(\.\d+)?([eE][-+]?\d+)?")
_RULE = re.compile(r"\|?(\s*:?-{3,}:?\s*\|?)+")


def cpu_description() -> tuple[str, list[str]]:
    """(the CPU's model name, its flags of note) from /proc/cpuinfo, else lscpu, else platform."""
    model, flags = "", set()
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        text = ""
    if "model name" not in text:
        try:
            text += subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout.replace(
                "Model name", "model name").replace("Flags", "flags")
        except (OSError, subprocess.SubprocessError):
            pass
    family = number = ""
    for line in text.splitlines():
        key, _, value = (part.strip() for part in line.partition(":"))
        if key == "model name" and not model:
            model = value
        elif key == "flags" and not flags:
            flags = set(value.split())
        elif key in ("cpu family", "CPU family") and not family:
            family = value
        elif key in ("model", "Model") and not number and value.isdigit():
            number = value
    # Virtual machines often name the CPU generically ("AMD EPYC"): family and model tell kinds apart.
    if model and family and number:
        model = f"{model} (family {family} model {number})"
    return model or platform.processor() or platform.machine(), [f for f in FLAGS_OF_NOTE if f in flags]


def environment() -> dict:
    """What a result records about where it ran. ``ENDOSTEREO_MACHINE`` names the machine (default:
    the host name)."""
    cpu, flags = cpu_description()
    return {"machine": os.environ.get("ENDOSTEREO_MACHINE") or platform.node(), "cpu": cpu,
            "cpu_flags_of_note": flags, "threads": torch.get_num_threads(), "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def command_line(argv: list[str] | None = None) -> str:
    """This process's command line as one would type it (``python3 benchmarks/x.py ...``)."""
    argv = list(sys.argv if argv is None else argv)
    if argv and argv[0].endswith(".py"):
        script = Path(argv[0]).resolve()
        argv[0] = str(script.relative_to(REPO)) if script.is_relative_to(REPO) else argv[0]
        argv.insert(0, "python3")
    return shlex.join(argv)


def jsonable(value, where: str = "figures"):
    """``value`` as plain JSON (numpy scalars become numbers); TypeError naming the figure otherwise."""
    if isinstance(value, np.generic):
        value = value.item()
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise TypeError(f"figure {where!r} is {value}, which JSON cannot hold: write None or a string")
        return value
    if isinstance(value, (list, tuple)):
        return [jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        bad = [k for k in value if not isinstance(k, str)]
        if bad:
            raise TypeError(f"figure {where!r} has a key {bad[0]!r} that is not a string")
        return {k: jsonable(v, f"{where}.{k}") for k, v in value.items()}
    raise TypeError(f"figure {where!r} is a {type(value).__name__} ({value!r:.60}), which JSON cannot hold: "
                    "use numbers, strings, None, lists or dicts")


def write_result(name: str, figures: dict, command: str | None = None, results_dir: Path = RESULTS_DIR,
                 *, about: str | None = None, **fields) -> Path:
    """Write ``results_dir/NAME.json`` (atomically) and return its path.

    The file holds ``name``, the machine (:func:`environment`), ``command`` (default: this
    process's command line), the date (ISO, to the minute), ``about`` if given, and ``figures``: a
    dict whose values are numbers or strings, lists of them, or lists of dicts (the rows of a
    table, one key per column). ``fields`` add or replace top-level entries, e.g. ``machine``,
    ``cpu`` and ``date`` for figures measured elsewhere, ``title``, or ``split`` (which data a
    figure was tuned on or held out from).
    """
    if not _NAME.fullmatch(name):
        raise ValueError(f"result name {name!r}: use letters, digits, '_', '-' and '.'")
    if not isinstance(figures, dict):
        raise TypeError(f"figures must be a dict of named figures, got a {type(figures).__name__}")
    result = {"name": name, **environment(), "command": command or command_line(),
              "date": datetime.now().strftime("%Y-%m-%dT%H:%M")}
    if about:
        result["about"] = about
    result.update(jsonable(fields, "fields"))
    result["figures"] = jsonable(figures)
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    path = results_dir / f"{name}.json"
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(result, indent=1, ensure_ascii=False, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(partial, path)
    return path


def read_results(results_dir: Path = RESULTS_DIR) -> list[dict]:
    """Every ``results_dir/*.json``, by name."""
    return [json.loads(p.read_text(encoding="utf-8")) for p in sorted(Path(results_dir).glob("*.json"))]


def _cell(text: str):
    text = text.strip()
    if not text:
        return None
    if _NUMBER.fullmatch(text):
        return float(text) if any(c in text for c in ".eE") else int(text)
    return text


def _table_line(line: str) -> bool:
    s = line.strip()
    return s.startswith("|") or " | " in s


def parse_tables(text: str) -> dict:
    """The tables in a script's printed output, as figures: ``{caption: [row dicts]}``, plus
    ``notes`` (the other lines from the first table on). A table is a run of lines split by ``|``
    (markdown, or columns joined by " | "); its caption is the line just above it, else what its
    header line carries after its last ``|``, else "table N"."""
    figures: dict = {}
    notes: list[str] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        j = i
        while j < len(lines) and _table_line(lines[j]):
            j += 1
        block = [line for line in lines[i:j] if not _RULE.fullmatch(line.strip())]
        if len(block) < 2:
            if figures and lines[i].strip() and not lines[i].startswith("wrote "):
                notes.append(lines[i].strip())
            i += 1
            continue
        header, tail = _split(block[0], header=True)
        columns = []
        for k, c in enumerate(header):
            c = c or f"column {k + 1}"
            columns.append(c if c not in columns else f"{c} ({k + 1})")
        rows = []
        for line in block[1:]:
            cells, _ = _split(line)
            rows.append({(columns[k] if k < len(columns) else f"column {k + 1}"): _cell(c) for k, c in enumerate(cells)})
        above = lines[i - 1].strip() if i and not _table_line(lines[i - 1]) else ""
        if above and notes and notes[-1] == above:
            notes.pop()
        caption = " ".join(filter(None, (above, tail))) or f"table {len(figures) + 1}"
        while caption in figures:
            caption += " (again)"
        figures[caption] = rows
        i = j
    if notes:
        figures["notes"] = notes
    return figures


def _split(line: str, header: bool = False) -> tuple[list[str], str]:
    s = line.strip()
    if not s.startswith("|"):
        return [c.strip() for c in s.split("|")], ""
    inner, _, tail = s[1:].rpartition("|")
    if tail.strip() and not header:  # no closing pipe: the tail is the last cell
        inner, tail = s[1:], ""
    return [c.strip() for c in inner.split("|")], tail.strip()


class _Tee:
    """``stream`` that also keeps a copy of what is written to it."""

    def __init__(self, stream) -> None:
        self.stream, self.copy = stream, io.StringIO()

    def write(self, text: str) -> int:
        self.copy.write(text)
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()

    def __getattr__(self, name: str):
        return getattr(self.stream, name)


def record_results(main: Callable[[], None], name: str, results_dir: Path = RESULTS_DIR) -> Path | None:
    """Run a benchmark script's ``main`` and write the tables it printed to ``results_dir/NAME.json``.

    ``--results-name NAME`` on the command line (taken out before ``main`` parses it) names the
    file instead; ``--results-name ''`` writes none. Nothing is written when ``main`` fails or
    prints no table. ``about`` is the first line of the script's docstring."""
    argv = sys.argv[1:]
    for k, arg in enumerate(argv):
        if arg == "--results-name" and k + 1 < len(argv):
            name = argv[k + 1]
            del argv[k:k + 2]
            break
        if arg.startswith("--results-name="):
            name = arg.partition("=")[2]
            del argv[k]
            break
    command = command_line()
    sys.argv[1:] = argv
    tee = _Tee(sys.stdout)
    sys.stdout = tee
    try:
        main()
    finally:
        sys.stdout = tee.stream
    figures = parse_tables(tee.copy.getvalue())
    if not name or not any(isinstance(v, list) and v and isinstance(v[0], dict) for v in figures.values()):
        return None
    doc = (getattr(sys.modules.get(getattr(main, "__module__", "")), "__doc__", None) or "").strip()
    kept = _kept_fields(Path(results_dir) / f"{name}.json")
    about = kept.pop("about", None) or (doc.splitlines()[0] if doc else None)
    path = write_result(name, figures, command, results_dir, about=about, **kept)
    print(f"results: {path}", file=sys.stderr)
    return path


def _kept_fields(path: Path) -> dict:
    """``title``, ``split`` and ``about`` of an earlier result of the same name, which a rerun
    keeps (they describe what was measured, often in more words than the script's first line)."""
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return {k: old[k] for k in ("title", "split", "about") if k in old}
