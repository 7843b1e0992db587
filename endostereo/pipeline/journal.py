"""What a run leaves to resume from: the journal ``frames.jsonl``, report.json's status, and the
check that a previous run in OUT may be continued."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import yaml

from endostereo.calibration.rectify import Rectification
from endostereo.errors import InputError
from endostereo.pipeline.settings import (
    CHANGED_DEFAULT_FLAGS, FINGERPRINT_BEFORE_SETTING, FINGERPRINT_DECIDED_BY, ReconstructSettings,
)
from endostereo.sinks.files import MESH_NAME, MESHES_DIR, REPORT_NAME, TRAJECTORY_NAME, frame_name

JOURNAL_NAME = "frames.jsonl"
RECTIFICATION_NAME = "rectification.yaml"
RECORDING_NAME = "recording.rrd"


class Journal:
    """``OUT/frames.jsonl``: one JSON line per finished frame, appended and flushed to disk."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh = None

    def read(self) -> dict[int, dict]:
        """Frame index -> its last record; a line cut off by a crash is ignored."""
        records: dict[int, dict] = {}
        if not self.path.is_file():
            return records
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                record = json.loads(line)
                records[int(record["index"])] = record
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                continue
        return records

    def append(self, record: dict) -> None:
        if self._fh is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("a", encoding="utf-8")
        self._fh.write(json.dumps(record) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read_report(out_dir: str | Path) -> dict | None:
    path = Path(out_dir) / REPORT_NAME
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def is_complete(out_dir: str | Path) -> bool:
    """Whether ``out_dir`` holds a finished run (report.json ``"status": "complete"``)."""
    report = read_report(out_dir)
    return bool(report) and report.get("status") == "complete"


_OUTPUT_FILES = (REPORT_NAME, JOURNAL_NAME, MESH_NAME, TRAJECTORY_NAME, RECTIFICATION_NAME, RECORDING_NAME)


def clear_outputs(out: Path) -> None:
    """Remove what a previous run wrote (only endostereo's own names, never other files)."""
    for name in _OUTPUT_FILES:
        (out / name).unlink(missing_ok=True)
    for kind in ("depth", "depth_raw", "confidence", "occlusion", "instrument"):
        folder = out / kind
        if folder.is_dir():
            for p in folder.iterdir():
                if p.is_file() and p.stem.isdigit() and p.suffix in (".exr", ".png"):
                    p.unlink()
    if (out / MESHES_DIR).is_dir():
        for p in (out / MESHES_DIR).iterdir():
            if p.is_file() and p.stem.isdigit() and p.suffix == ".ply":
                p.unlink()


def has_previous_run(out: Path, settings: ReconstructSettings) -> bool:
    """Whether ``out`` holds a previous run; InputError when it does and the settings say
    neither ``resume`` nor ``overwrite`` (checked before any work, so nothing is spent on a run
    that cannot start)."""
    found = (out / REPORT_NAME).is_file() or (out / JOURNAL_NAME).is_file()
    if found and not (settings.resume or settings.overwrite):
        raise InputError(
            f"{out} holds a previous run; pass --resume to continue it or --overwrite to start over "
            "(or choose another --out)"
        )
    return found


def _flag_value(value) -> str:
    """A setting's value as its flag takes it: lists comma-separated (``--sttr-scales 1``)."""
    if isinstance(value, (list, tuple)):
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value)
    return str(value)


def previous_run(out: Path, settings: ReconstructSettings, rect: Rectification) -> dict[int, dict]:
    """Records of frames finished by a previous run in ``out`` (resume), after checking that it
    used the same settings; an empty dict for a fresh run."""
    if not has_previous_run(out, settings):
        return {}
    if settings.overwrite:
        clear_outputs(out)
        return {}
    report = read_report(out) or {}
    before = report.get("settings_fingerprint")
    if before is not None:
        now = json.loads(json.dumps(settings.fingerprint()))
        # What runs made before a setting existed did, where that setting mattered to that run
        # (an SGBM run never had an STTR setting).
        shape = {k: before[k] for k in FINGERPRINT_DECIDED_BY if k in before}
        mattered = set(ReconstructSettings(**shape).fingerprint())
        before = {**{k: v for k, v in FINGERPRINT_BEFORE_SETTING.items() if k not in before and k in mattered},
                  **before}
        # A setting one side leaves out (it did not matter there) had its default value (as JSON
        # has it: a tuple default compares as the list a report holds).
        shown = lambda fp, k: json.loads(json.dumps(fp.get(k, getattr(ReconstructSettings, k, None))))  # noqa: E731
        changed = sorted(k for k in set(before) | set(now) if shown(before, k) != shown(now, k))
        if changed:
            detail = ", ".join(f"{k}: {shown(before, k)!r} -> {shown(now, k)!r}" for k in changed)
            flags = [f"{CHANGED_DEFAULT_FLAGS[k]} {_flag_value(shown(before, k))}" for k in changed
                     if k in CHANGED_DEFAULT_FLAGS]
            hint = f" (pass {' '.join(flags)} to continue the previous run)" if flags else ""
            raise InputError(f"cannot resume {out}: settings differ from the previous run ({detail}){hint}; "
                             "use the same settings, or --overwrite")
    saved = out / RECTIFICATION_NAME
    if saved.is_file():
        old = yaml.safe_load(saved.read_text(encoding="utf-8")) or {}
        new = rect.to_dict()
        if any(not np.allclose(np.asarray(old.get(k, np.nan), dtype=float), np.asarray(new[k]), atol=1e-9)
               for k in ("P1", "P2", "R1", "R2")):
            raise InputError(f"cannot resume {out}: the calibration or rectification changed since the previous run")
    done = {}
    for index, record in Journal(out / JOURNAL_NAME).read().items():
        if record.get("status") == "done" and (out / "depth" / f"{frame_name(index)}.exr").is_file():
            done[index] = record
    return done
