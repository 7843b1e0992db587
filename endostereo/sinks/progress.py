"""A progress bar (tqdm, on stderr): frames done of the run, frames per second, ETA, share kept."""
from __future__ import annotations

import logging
import sys
from typing import TextIO

from tqdm import tqdm

from endostereo.results import FrameResult, Mesh, RunSummary


class ProgressSink:
    """Shows ``reconstruct  40%|####      | 12/30 [00:04<00:06, 2.91 frame/s, kept=87%]``.

    ``meta`` of ``on_start`` gives ``frames_total`` (frames of the run's range) and
    ``frames_already_done`` (done by an earlier run, counted as done at the start).
    """

    def __init__(self, file: TextIO | None = None, desc: str = "reconstruct", disable: bool = False) -> None:
        self.file = file if file is not None else sys.stderr
        self.desc = desc
        self.disable = disable
        self._bar: tqdm | None = None
        self._skipped = 0

    def on_start(self, meta: dict) -> None:
        total = meta.get("frames_total")
        self._bar = tqdm(
            total=total, initial=int(meta.get("frames_already_done", 0)), desc=self.desc, unit="frame",
            file=self.file, dynamic_ncols=True, disable=self.disable, smoothing=0.1,
            # Frames replayed from an earlier run arrive fast; rates count this run's frames only.
            mininterval=0.2,
        )

    def on_frame(self, result: FrameResult) -> None:
        if self._bar is None or result.replayed:
            return
        postfix = {"kept": f"{100.0 * result.kept_fraction:.0f}%"}
        if self._skipped:
            postfix["skipped"] = self._skipped
        self._bar.set_postfix(postfix, refresh=False)
        self._bar.update(1)

    def on_skipped(self, index: int, reason: str) -> None:
        """A frame that could not be read (the pipeline calls this beside the Sink protocol and
        logs the reason)."""
        self._skipped += 1
        if self._bar is not None:
            self._bar.set_postfix({"skipped": self._skipped}, refresh=False)
            self._bar.update(1)

    def on_partial_mesh(self, index: int, mesh: Mesh) -> None:
        pass

    def on_finish(self, summary: RunSummary) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class _AboveBars(logging.Handler):
    """Writes log lines on the current stderr above running progress bars (not through them)."""

    def emit(self, record: logging.LogRecord) -> None:
        tqdm.write(self.format(record), file=sys.stderr)


def log_above_progress_bars() -> None:
    """Show endostereo's log messages (INFO and up) as ``endostereo: ...`` lines on stderr."""
    logger = logging.getLogger("endostereo")
    if not any(isinstance(h, _AboveBars) for h in logger.handlers):
        handler = _AboveBars()
        handler.setFormatter(logging.Formatter("endostereo: %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
