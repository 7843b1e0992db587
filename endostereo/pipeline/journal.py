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
from endostereo.pipeline.settings import REPORT_FORMAT_VERSION, ReconstructSettings, changed_settings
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


def check_format(out: Path, report: dict) -> None:
    """InputError unless ``report`` (OUT's report.json) has this endostereo's report format: a run
    of another format is finished by the version that made it, or started over."""
    version = report.get("version")
    if version != REPORT_FORMAT_VERSION:
        made_by = report.get("versions", {}).get("endostereo", "an earlier endostereo")
        raise InputError(f"{out} holds a run of report format {version} (made by endostereo {made_by}); this "
                         f"endostereo writes format {REPORT_FORMAT_VERSION}. Finish that run with endostereo "
                         f"{made_by}, or start over here with --overwrite")


def finished_report(out: Path, settings: ReconstructSettings, selected: int | None = None) -> dict | None:
    """OUT's report.json when it holds a complete run of this report format made with these
    settings (and, given ``selected``, as many selected frames), else None."""
    report = read_report(out)
    if not report or report.get("status") != "complete" or report.get("version") != REPORT_FORMAT_VERSION \
            or report.get("settings_fingerprint") != settings.fingerprint():
        return None
    if selected is not None and report.get("frames", {}).get("selected") != selected:
        return None
    return report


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
    if found and not (settings.run.resume or settings.run.overwrite):
        raise InputError(
            f"{out} holds a previous run; pass --resume to continue it or --overwrite to start over "
            "(or choose another --out)"
        )
    return found


def previous_run(out: Path, settings: ReconstructSettings, rect: Rectification) -> dict[int, dict]:
    """Records of frames finished by a previous run in ``out`` (resume), after checking that it
    was made by this report format with the same settings; an empty dict for a fresh run."""
    if not has_previous_run(out, settings):
        return {}
    if settings.run.overwrite:
        clear_outputs(out)
        return {}
    report = read_report(out) or {}
    if report:
        check_format(out, report)
        before = report.get("settings_fingerprint") or {}
        changed = changed_settings(before, settings.fingerprint())
        if changed:
            raise InputError(f"cannot resume {out}: settings differ from the previous run ({'; '.join(changed)}); "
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
