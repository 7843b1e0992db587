"""Building and loading the C kernels: the fused attention (``fused_attention.c``) and the
Winograd convolution (``winograd.c``); their two widths, the compiler and OpenMP
runtime they need, and the cache of compiled libraries.

Each kernel is plain C with no dependencies, compiled with the system's C compiler at first use
and cached (``$ENDOSTEREO_CACHE`` or ``~/.cache/endostereo``, keyed by source, flags and the
OpenMP library), in two builds (:data:`WIDTHS`): 8-lane vectors for AVX2 and, on CPUs with
AVX-512, 16-lane ones for heads of a multiple of 16 channels (``ENDOSTEREO_FUSED_ATTENTION=avx2``
keeps to the first). It runs on torch's own OpenMP threads: the library links the libgomp torch
loaded, since a second thread pool would fight torch's spinning threads for the cores. Where no
compiler is found, the CPU lacks AVX2/FMA, torch uses another OpenMP runtime, or
``ENDOSTEREO_FUSED_ATTENTION=0`` is set, :func:`available` is False and attention runs on torch's
operators. :mod:`endostereo.sttr.fused_attention` calls the kernel.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("fused_attention.c")
WINOGRAD_SOURCE = Path(__file__).with_name("winograd.c")
CFLAGS = ("-O3", "-fopenmp", "-fPIC", "-shared", "-ffreestanding", "-nostdlib", "-fno-math-errno")
#: The builds, by float lanes of the forward pass's vectors (``VL`` in the C source): the CPU flags
#: each needs, its compiler flags and its queries per block (``QB``: the key run is loaded once
#: for all of them; AVX-512's 32 vector registers hold 16 logit vectors, AVX2's 16 hold 8: 16
#: queries of one vector, 4 of two) and its keys per block (``KB``).
#: The 16-lane build takes heads whose dimension is a multiple of 16.
WIDTHS = {8: (("avx2", "fma"), ("-mavx2", "-mfma", "-DVL=8"), 4, 16),
          16: (("avx512f", "avx2", "fma"), ("-mavx512f", "-mavx2", "-mfma", "-DVL=16"), 16, 16)}
#: "0" runs attention on torch's operators; "avx2" keeps the kernel to its 8-lane build.
DISABLE_ENV = "ENDOSTEREO_FUSED_ATTENTION"
COMPILE_TIMEOUT_S = 120

_lock = threading.Lock()
_state: dict[object, object] = {}


def cache_dir() -> Path:
    return Path(os.environ.get("ENDOSTEREO_CACHE") or Path.home() / ".cache" / "endostereo")


def _cpu_flags() -> set[str]:
    try:
        return set(next((line for line in open("/proc/cpuinfo") if line.startswith("flags")), "").split())
    except OSError:
        return set()


def loaded_libgomp() -> Path | None:
    """The GNU OpenMP runtime torch loaded (the copy in torch's own directory where another
    package loaded one too), or None where torch runs on another runtime."""
    try:
        found = {Path(line.split()[-1]) for line in open("/proc/self/maps") if "/libgomp" in line and ".so" in line}
    except OSError:
        return None
    torch_dir = Path(torch.__file__).resolve().parent
    ours = sorted(p for p in found if torch_dir in p.resolve().parents or torch_dir.parent / "torch.libs" in p.parents)
    return (ours or sorted(found) or [None])[0]


def compiler() -> str | None:
    """The C compiler the kernel is built with: $CC, else cc, gcc or clang on PATH; None if none."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")


def _compile(target: Path, libgomp: Path, flags: tuple[str, ...], source: Path) -> None:
    compiler_path = compiler()
    if compiler_path is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=target.parent, suffix=".so", delete=False) as tmp:
        partial = Path(tmp.name)
    try:
        # Linked to torch's own libgomp: its parallel regions run on torch's threads.
        cmd = [compiler_path, *flags, "-o", str(partial), str(source), str(libgomp)]
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
        if run.returncode != 0:
            raise RuntimeError(f"{compiler_path} failed on {source}: {run.stderr.strip()[-2000:]}")
        partial.replace(target)  # atomic: a concurrent process sees the whole library or none
    finally:
        partial.unlink(missing_ok=True)


def _built(source: Path, lanes: int, extra_flags: tuple[str, ...] = (),
           switch_env: str | None = None) -> ctypes.CDLL:
    """``source`` compiled for vectors of ``lanes`` floats and loaded, from the cache when built
    before; RuntimeError (or OSError) with the reason where it cannot run here. ``switch_env``:
    the environment variable that switches this kernel off ("0") or to 8 lanes ("avx2")."""
    switch = os.environ.get(switch_env, "1") if switch_env else "1"
    if switch == "0":
        raise RuntimeError(f"{switch_env}=0")
    if lanes != 8 and switch == "avx2":
        raise RuntimeError(f"{switch_env}=avx2")
    needs, flags, _, _ = WIDTHS[lanes]
    missing = set(needs) - _cpu_flags()
    if missing:
        raise RuntimeError(f"this CPU lacks {', '.join(sorted(missing))} for the {lanes}-lane build")
    libgomp = loaded_libgomp()
    if libgomp is None:
        raise RuntimeError("torch does not run on GNU OpenMP here")
    flags = CFLAGS + flags + extra_flags
    key = source.read_bytes() + " ".join(flags).encode() + str(libgomp.resolve()).encode()
    target = cache_dir() / f"{source.stem}-{hashlib.sha256(key).hexdigest()[:16]}.so"
    if not target.exists():
        _compile(target, libgomp, flags, source)
    return ctypes.CDLL(str(target))


def _loaded(name: str, lanes: int, load):
    """``load(lanes)`` once per (name, lanes) under the lock; None, with the reason logged once,
    where it fails."""
    with _lock:
        if (name, lanes) in _state:
            return _state[name, lanes]
        try:
            fns = load(lanes)
        except (OSError, RuntimeError, AttributeError, subprocess.SubprocessError) as exc:
            # A CPU without the wider build's flags is no news; a failed build on one with them is.
            quiet = lanes != 8 and not set(WIDTHS[lanes][0]) <= _cpu_flags()
            (log.debug if quiet else log.info)("STTR %s: no %d-lane kernel: %s", name, lanes, exc)
            fns = None
        _state[name, lanes] = fns
        return fns


def _attention(lanes: int):
    lib = _built(SOURCE, lanes, (f"-DQB={WIDTHS[lanes][2]}",), switch_env=DISABLE_ENV)
    i64, ptr = ctypes.c_longlong, ctypes.c_void_p
    forward = lib.relative_attention
    forward.restype = None
    forward.argtypes = [ptr] * 6 + [i64] * 6 + [ctypes.c_float, i64, i64, ptr, i64]
    backward = lib.relative_attention_backward
    backward.restype = None
    backward.argtypes = [ptr] * 13 + [i64] * 8 + [ptr, i64]
    return forward, backward


class WinogradKernels(NamedTuple):
    """The ctypes functions of ``winograd.c`` (its comments give their arguments)."""

    transform_in: Callable[..., None]
    products: Callable[..., None]
    transform_out: Callable[..., None]
    moments: Callable[..., None]


def _winograd(lanes: int) -> WinogradKernels:
    lib = _built(WINOGRAD_SOURCE, lanes)
    i64, ptr = ctypes.c_longlong, ctypes.c_void_p
    transform_in = lib.winograd_input
    transform_in.restype = None
    transform_in.argtypes = [ptr] * 3 + [i64] * 7 + [ptr, ptr, i64]
    products = lib.winograd_products
    products.restype = None
    products.argtypes = [ptr] * 3 + [i64] * 4
    transform_out = lib.winograd_output
    transform_out.restype = None
    transform_out.argtypes = [ptr, i64, i64, ptr, i64, i64, i64, i64, ptr] + [i64] * 12
    moments = lib.channel_moments
    moments.restype = None
    moments.argtypes = [ptr, i64, i64, ptr, i64]
    return WinogradKernels(transform_in, products, transform_out, moments)


def library(lanes: int = 8):
    """The attention kernel built for vectors of ``lanes`` floats (8: AVX2, 16: AVX-512), a pair
    of ctypes functions (forward, backward), building it on first use; None where it cannot run
    here (the reason is logged once)."""
    return _loaded("attention", lanes, _attention)


def winograd_library(lanes: int = 8):
    """The Winograd convolution's parts (``winograd.c``) built for ``lanes`` floats
    (:class:`WinogradKernels`); None where they cannot run here, as for :func:`library`."""
    return _loaded("winograd", lanes, _winograd)


def lanes_for(head_dim: int) -> int:
    """The widest build that runs heads of ``head_dim`` channels here (16 lanes needs AVX-512 and
    a multiple of 16, else 8); the kernel must be :func:`available`."""
    return 16 if head_dim % 16 == 0 and library(16) is not None else 8


def builds() -> list[int]:
    """The lane counts whose kernel runs here (tests compare them): [] without the kernel, [8]
    on AVX2 CPUs, [8, 16] with AVX-512."""
    return [lanes for lanes in WIDTHS if library(lanes) is not None]


def build_for(head_dim: int, lanes: int | None) -> int:
    """``lanes``, checked to run heads of ``head_dim`` here (ValueError otherwise); None: :func:`lanes_for`."""
    if lanes is None:
        return lanes_for(head_dim)
    if library(lanes) is None or head_dim % lanes:
        raise ValueError(f"no {lanes}-lane kernel for heads of {head_dim} channels here (builds: {builds()})")
    return lanes


def query_block(lanes: int) -> int:
    """Queries per block of the ``lanes`` build (its scratch holds that many rows)."""
    return WIDTHS[lanes][2]


def padded_width(width: int, lanes: int) -> int:
    """Logit rows of the ``lanes`` build hold ``width`` keys rounded up to its key block."""
    block = WIDTHS[lanes][3]
    return (width + block - 1) // block * block


def available() -> bool:
    return library(8) is not None
