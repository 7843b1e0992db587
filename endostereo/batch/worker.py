"""What runs inside the Ray cluster: one case per task (:func:`run_case`), and the
:class:`Monitor` actor the tasks report their progress to.

Heavy modules (the pipeline: OpenCV, Open3D, torch) are imported inside the task, so the
driver and the monitor's process stay light.
"""
from __future__ import annotations

import copy
import os
import socket
import time
import traceback
from typing import Any

from endostereo.errors import CalibrationError, InputError

#: What an attempt's ``outcome`` says when its worker process or node died under it.
WORKER_LOST = "worker lost"
#: A case's ``not_retried`` when it failed with an input error (see :func:`is_input_error`).
INPUT_ERROR_NOT_RETRIED = ("not retried: an input error fails the same way on every attempt "
                           "(fix the input and run the batch again)")


def is_input_error(exc: BaseException) -> bool:
    """Whether ``exc`` reports bad input: an :class:`~endostereo.errors.InputError` or
    :class:`~endostereo.errors.CalibrationError` (or a subclass), directly or as the cause of a
    Ray ``RayTaskError``. Such a failure is deterministic, so its case fails at once; any other
    exception (a crash: a bug, a transient I/O or memory error) is retried, and so is a lost
    worker. Any other :class:`~endostereo.errors.EndostereoError` (a missing viewer or tool) is
    about the machine, not the input, and is retried too (another node may have what it lacks)."""
    deterministic = (InputError, CalibrationError)
    return isinstance(exc, deterministic) or isinstance(getattr(exc, "cause", None), deterministic)


class Monitor:
    """Live state of one batch, held by a Ray actor (0 CPUs) that every task reports to.

    Times are seconds on the actor's clock since it started, so attempts on machines whose
    clocks differ still line up. Per case: ``running`` and ``attempts``, each attempt a dict
    ``{host, pid, node, started_s, last_s, frames, outcome}`` (outcome None while it runs).
    """

    def __init__(self) -> None:
        self._t0 = time.monotonic()
        self._cases: dict[str, dict] = {}
        self._frames = 0

    def _now(self) -> float:
        return round(time.monotonic() - self._t0, 3)

    def started(self, name: str, host: str, pid: int, node: str) -> int:
        """A task began ``name``; returns how many attempts of it began before in this batch.
        An earlier attempt still without an outcome lost its worker."""
        case = self._cases.setdefault(name, {"running": False, "attempts": []})
        for attempt in case["attempts"]:
            if attempt["outcome"] is None:
                attempt["outcome"] = WORKER_LOST
        now = self._now()
        case["attempts"].append({"host": host, "pid": pid, "node": node, "started_s": now, "last_s": now,
                                 "frames": 0, "outcome": None})
        case["running"] = True
        return len(case["attempts"]) - 1

    def frame(self, name: str) -> None:
        """``name`` finished one more frame (not one replayed from an earlier run)."""
        attempt = self._cases[name]["attempts"][-1]
        attempt["frames"] += 1
        attempt["last_s"] = self._now()
        self._frames += 1

    def finished(self, name: str, outcome: str) -> None:
        case = self._cases[name]
        case["attempts"][-1].update(outcome=outcome, last_s=self._now())
        case["running"] = False

    def snapshot(self) -> dict:
        """``{"elapsed_s", "frames" (all cases, this batch), "cases": {name: state}}``."""
        return {"elapsed_s": self._now(), "frames": self._frames, "cases": copy.deepcopy(self._cases)}


class MonitorSink:
    """A pipeline sink that tells the monitor about each newly computed frame."""

    def __init__(self, monitor: Any, name: str) -> None:
        self.monitor = monitor
        self.name = name

    def on_start(self, meta: dict) -> None:
        pass

    def on_frame(self, result) -> None:
        if not result.replayed:
            self.monitor.frame.remote(self.name)  # fire and forget: progress must never slow a case

    def on_partial_mesh(self, index: int, mesh) -> None:
        pass

    def on_finish(self, summary) -> None:
        pass


def report_frames(report: dict | None) -> dict:
    """Frames selected, done and skipped (corrupt) from a case's report.json."""
    frames = (report or {}).get("frames", {})
    return {"selected": frames.get("selected"), "done": frames.get("done"),
            "skipped": len(frames.get("skipped", {}))}


def _start(monitor: Any, name: str) -> int:
    """Report the start to the monitor; returns the attempt number (0: first in this batch)."""
    import ray

    try:
        return ray.get(monitor.started.remote(name, socket.gethostname(), os.getpid(),
                                              ray.get_runtime_context().get_node_id()), timeout=60)
    except ray.exceptions.RayError:
        return 1  # no monitor: assume a retry, so the case resumes rather than starts over


def _use_reserved_cpus() -> None:
    """Size torch's and OpenCV's thread pools to the CPUs Ray reserved for this task. Ray sets
    OMP_NUM_THREADS per task, but a reused worker's torch keeps the pool of its first task, and
    OpenCV would use every core of the node, oversubscribing it with the other cases."""
    import cv2
    import ray
    import torch

    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU")
    if cpus:
        threads = max(1, int(cpus))
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)


def run_case(video_dir: str, out_dir: str, name: str, overrides: dict, overwrite: bool, monitor: Any) -> dict:
    """The Ray task: reconstruct one case as ``endostereo reconstruct VIDEO_DIR --out OUT_DIR``
    with ``overrides`` (flags given on the command line; each case's endostereo.yaml fills in
    the rest), resuming what an earlier attempt or run left. With ``overwrite`` only the
    batch's first attempt of the case starts over; a retry resumes it.

    Returns:
        ``{"status": "complete" | "failed", "error", "traceback", "input_error", "frames",
        "host"}``; errors of the case are returned, not raised, so the driver decides about
        retries (``input_error``: :func:`is_input_error`, never retried).
    """
    from endostereo.pipeline import ReconstructSettings, read_report, reconstruct

    _use_reserved_cpus()
    fresh = _start(monitor, name) == 0 and overwrite
    result: dict[str, Any] = {"status": "failed", "error": None, "traceback": None, "input_error": False,
                              "host": socket.gethostname()}
    outcome = "interrupted"
    try:
        values = {**overrides, "progress": False, "resume": not fresh, "overwrite": fresh}
        if values.get("rerun", "save") == "off":
            values["partial_mesh_every"] = 0  # no live viewer wants partial meshes: do not extract them
        settings = ReconstructSettings.load(video_dir, **values)
        summary = reconstruct(video_dir, out_dir, settings, sinks=[MonitorSink(monitor, name)])
        result.update(status=summary.report.get("status", "complete"), frames=report_frames(summary.report))
        outcome = result["status"]
    except Exception as exc:  # noqa: BLE001 - any error of one case is reported, never fatal to the batch
        result.update(error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(),
                      input_error=is_input_error(exc), frames=report_frames(read_report(out_dir)))
        outcome = result["error"]
    finally:
        _finish(monitor, name, outcome)
    return result


def _finish(monitor: Any, name: str, outcome: str) -> None:
    """Report the end, and wait for it: the driver reads the monitor once the task returns."""
    import ray

    try:
        ray.get(monitor.finished.remote(name, outcome), timeout=60)
    except ray.exceptions.RayError:
        pass
