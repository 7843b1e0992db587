"""Which cases a batch runs and where each one's outputs go.

A CASE argument is one of:

* a VIDEO_DIR (a folder holding one recording);
* a glob of VIDEO_DIRs (``'archive/*/keyframe_*'``, quoted so the shell leaves it alone);
* a list file: a text file with one VIDEO_DIR or glob per line; blank lines and ``#`` comments
  are ignored, relative paths are relative to the list file's folder.

Each case writes to ``OUT/<name>/``. The name is the folder's name; when two cases share it
(SCARED's ``dataset_1/keyframe_1`` and ``dataset_2/keyframe_1``), the shortest trailing parts of
their paths that tell them apart are used instead (``OUT/dataset_1/keyframe_1/``).
"""
from __future__ import annotations

import glob
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from endostereo.errors import InputError

_GLOB_CHARS = set("*?[")


@dataclass(frozen=True)
class Case:
    """One recording of a batch.

    Attributes:
        name: its name in ``OUT`` and batch.json (may contain ``/`` when folder names clash).
        video_dir: the VIDEO_DIR, absolute.
        out_dir: where its outputs go (``OUT/<name>``), absolute.
    """

    name: str
    video_dir: Path
    out_dir: Path


def is_batch_spec(spec: str) -> bool:
    """Whether one CASE argument may stand for several cases (a list file or a glob)."""
    path = Path(spec)
    return path.is_file() or (not path.exists() and bool(_GLOB_CHARS & set(spec)))


def _expand(spec: str, base: Path, origin: str) -> list[Path]:
    """The folders one CASE stands for; ``origin`` names where it came from, for errors."""
    path = Path(spec).expanduser()
    if not path.is_absolute():
        path = base / path
    if path.is_dir():
        return [path]
    if path.is_file():
        if origin != "command line":
            raise InputError(f"{origin}: {spec} is a file; a list file cannot name another list file")
        return _read_list(path)
    if _GLOB_CHARS & set(spec):
        found = sorted(Path(p) for p in glob.glob(str(path)) if Path(p).is_dir())
        if not found:
            raise InputError(f"{origin}: the pattern {spec} matches no folder")
        return found
    raise InputError(f"{origin}: case {spec} does not exist")


def _read_list(path: Path) -> list[Path]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the list of cases {path}: {exc}") from None
    folders: list[Path] = []
    for number, line in enumerate(lines, start=1):
        entry = line.split("#", 1)[0].strip()
        if entry:
            folders += _expand(entry, path.parent, f"{path}:{number}")
    if not folders:
        raise InputError(f"the list of cases {path} names no case")
    return folders


def unique_names(folders: list[Path]) -> list[str]:
    """Folder names, lengthened with parent folders (``a/x``, ``b/x``) until no two are equal."""
    depth = {folder: 1 for folder in folders}
    while True:
        names = {folder: "/".join(folder.parts[-depth[folder]:]) for folder in folders}
        clashes: dict[str, list[Path]] = {}
        for folder, name in names.items():
            clashes.setdefault(name, []).append(folder)
        grown = False
        for group in clashes.values():
            if len(group) > 1:
                for folder in group:
                    if depth[folder] < len(folder.parts) - 1:  # never the bare root "/"
                        depth[folder] += 1
                        grown = True
        if not grown:
            return [names[folder] for folder in folders]


def collect_cases(specs: Iterable[str | Path], out_dir: str | Path) -> list[Case]:
    """The cases named by CASE arguments (folders, globs, list files), in order, each once.

    Folders inside ``out_dir`` are left out (a glob like ``archive/*`` with ``--out
    archive/results`` would otherwise take the results for a case).

    Raises:
        InputError: a CASE that does not exist, a glob that matches nothing, an empty list.
    """
    out = Path(out_dir).expanduser().resolve()
    folders: list[Path] = []
    seen: set[Path] = set()
    for spec in specs:
        for folder in _expand(str(spec), Path.cwd(), "command line"):
            folder = folder.resolve()
            if folder == out or out in folder.parents or folder in seen:
                continue
            seen.add(folder)
            folders.append(folder)
    if not folders:
        raise InputError("no case to reconstruct (every CASE given lies inside --out)")
    return [Case(name, folder, out / name) for name, folder in zip(unique_names(folders), folders)]
