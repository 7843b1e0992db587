"""The sink protocol."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

from endostereo.results import FrameResult, Mesh, RunSummary


@runtime_checkable
class Sink(Protocol):
    """Receives a run's results. Each method must be cheap relative to the network or run on
    a background thread of its own; a sink must never modify what it receives."""

    def on_start(self, meta: dict) -> None:
        """Called once before the first frame. ``meta`` holds settings, image size, K_rect, fps."""

    def on_frame(self, result: FrameResult) -> None:
        """Called once per processed frame, in frame order."""

    def on_partial_mesh(self, index: int, mesh: Mesh) -> None:
        """Optionally called while fusing with the mesh so far (after frame ``index``)."""

    # Optional: ``on_skipped(index, reason)``; and ``on_keyframe_mesh(index, time_s, mesh)``,
    # called in dynamic scenes with the surface at each keyframe (instead of partial meshes).

    def on_finish(self, summary: RunSummary) -> None:
        """Called once at the end, also after an interruption (with what was done)."""
