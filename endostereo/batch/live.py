"""The live summary of a batch: one refreshed tqdm line plus a line per finished case.

``batch  2/5 cases [01:10<01:45, failed=1, running=2, frames=48, 0.69 frame/s]``
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import TextIO

from tqdm import tqdm


@dataclass
class BatchProgress:
    """The state of a running batch, as the driver sees it after each poll.

    Attributes:
        cases: cases of the batch, finished before it included.
        complete, failed: cases finished so far (complete includes those finished before).
        running: cases a worker is working on now (the rest wait for a free slot).
        frames: frames computed in this batch, over the whole cluster.
        elapsed_s: seconds since the batch's first task was submitted.
        attempts: running case -> its current attempt (host, pid, frames, ...), see Monitor.
    """

    cases: int
    complete: int = 0
    failed: int = 0
    running: int = 0
    frames: int = 0
    elapsed_s: float = 0.0
    attempts: dict[str, dict] = field(default_factory=dict)

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.elapsed_s if self.elapsed_s > 0 else 0.0

    @property
    def pending(self) -> int:
        return self.cases - self.complete - self.failed - self.running


class LiveSummary:
    """Shows :class:`BatchProgress` as a tqdm bar over cases (on stderr by default)."""

    def __init__(self, cases: int, already_complete: int, file: TextIO | None = None, disable: bool = False) -> None:
        self.file = file if file is not None else sys.stderr
        self._bar = tqdm(total=cases, initial=already_complete, desc="batch", unit="case", file=self.file,
                         dynamic_ncols=True, disable=disable, mininterval=0.5)
        self._finished = already_complete

    def update(self, progress: BatchProgress) -> None:
        self._bar.set_postfix_str(f"failed={progress.failed}, running={progress.running}, "
                                  f"frames={progress.frames}, {progress.frames_per_s:.2f} frame/s", refresh=False)
        finished = progress.complete + progress.failed
        self._bar.update(finished - self._finished)
        self._finished = finished
        self._bar.refresh()

    def message(self, text: str) -> None:
        """A line above the bar (a case finished, failed, is retried)."""
        if not self._bar.disable:
            self._bar.write(text, file=self.file)

    def close(self) -> None:
        self._bar.close()
