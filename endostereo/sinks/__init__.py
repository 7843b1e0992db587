"""Sinks receive what the pipeline computes: files, the Rerun recording, progress.

The pipeline knows none of them by name; each has ``on_start``, ``on_frame`` and ``on_finish``.
"""

from endostereo.sinks.base import Sink

__all__ = ["Sink"]
