"""Plumbing of the pipeline's threads: bounded queues that give up when the run stops, threads
that hand their error to the calling thread, and sinks fed on threads of their own."""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

#: Ends a queue's stream.
END = object()


class Abort(Exception):
    """Another thread failed; this one stops."""


@dataclass
class Flags:
    """Shared by all threads of a run.

    Attributes:
        halt: stop producing frames (Ctrl-C, --strict); what is queued is still finished.
        abort: a thread failed; every thread stops now.
        errors: what the failed threads raised.
    """

    halt: threading.Event = field(default_factory=threading.Event)
    abort: threading.Event = field(default_factory=threading.Event)
    errors: list[BaseException] = field(default_factory=list)


def put(q: queue.Queue, item: Any, flags: Flags, stop_on_halt: bool = False) -> bool:
    """Put with back-pressure; gives up (False) when the run aborts (or halts, for producers)."""
    while True:
        if flags.abort.is_set() or (stop_on_halt and flags.halt.is_set()):
            return False
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue


def get(q: queue.Queue, flags: Flags) -> Any:
    """Get, raising :class:`Abort` when the run aborts."""
    while True:
        if flags.abort.is_set():
            raise Abort()
        try:
            return q.get(timeout=0.1)
        except queue.Empty:
            continue


def make_thread(name: str, target: Callable[[], None], flags: Flags) -> threading.Thread:
    """A (not yet started) thread ``endostereo-<name>`` whose error aborts the run and is kept
    in ``flags.errors`` for the calling thread to raise."""
    def run() -> None:
        try:
            target()
        except Abort:
            pass
        except BaseException as exc:  # noqa: BLE001 - handed to the calling thread
            flags.errors.append(exc)
            flags.abort.set()

    return threading.Thread(target=run, name=f"endostereo-{name}", daemon=True)


class SinkWorker:
    """A sink fed, in frame order, through a queue of its own on a thread of its own.

    Items are ``(method name, args)`` tuples, then :data:`END`.
    """

    def __init__(self, sink: Any, number: int, depth: int) -> None:
        self.sink = sink
        self.number = number
        self.queue: queue.Queue = queue.Queue(depth)
        self.busy_s = 0.0

    @property
    def name(self) -> str:
        return f"sink {self.number} ({type(self.sink).__name__})"

    def run(self, flags: Flags) -> None:
        while True:
            item = get(self.queue, flags)
            if item is END:
                return
            method, args = item
            t0 = time.perf_counter()
            getattr(self.sink, method)(*args)
            self.busy_s += time.perf_counter() - t0
