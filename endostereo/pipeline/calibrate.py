"""``endostereo calibrate solve`` as a library call: source -> detections -> views -> solution -> report.

A folder of pairs uses every pair (or, when it holds more than ``max_views``, the best-spread
``max_views`` of them); a recording is sampled every ``every``-th frame and the views chosen by
:mod:`endostereo.calibration.select`. Nothing is written here: the caller writes files only once
this returns, so a failed calibration leaves no file behind.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from endostereo.calibration.boards import BoardSpec
from endostereo.calibration.detect import BoardDetector, sharpness
from endostereo.calibration.report import build_report
from endostereo.calibration.select import Candidate, pose_descriptor, select_views
from endostereo.calibration.solve import Solution, SolveOptions, StereoView, solve_stereo
from endostereo.io.pairs import is_pair_folder, iter_pair_images, iter_recording, list_pairs, open_source
from endostereo.errors import InputError

#: Candidate frames examined in a recording when ``every`` is not given.
TARGET_CANDIDATES = 300


@dataclass(frozen=True)
class WorkflowOptions:
    """Where views come from and how many.

    Attributes:
        max_views: at most this many views go into the solve.
        every: examine every ``every``-th frame of a recording (None: about
            :data:`TARGET_CANDIDATES` frames evenly over the recording).
        layout: recording layout (see ``endostereo.io.video_dir``); None detects it.
        progress: show progress bars.
    """

    max_views: int = 40
    every: int | None = None
    layout: str | None = None
    progress: bool = True
    solve: SolveOptions = field(default_factory=SolveOptions)


@dataclass
class CalibrationRun:
    solution: Solution
    report: dict


def _detect_all(frames: Iterable[tuple[str, np.ndarray, np.ndarray]], detector: BoardDetector, board: BoardSpec,
                total: int | None, progress: bool, desc: str) -> tuple[list[Candidate], list[StereoView], tuple[int, int]]:
    """Detect in every frame -> (candidates with a board in both images, all views, image size)."""
    candidates, views = [], []
    size: tuple[int, int] | None = None
    for name, left, right in tqdm(frames, total=total, desc=desc, unit="pair", disable=not progress):
        if left.shape[:2] != right.shape[:2]:
            raise InputError(f"{name}: left is {left.shape[1]}x{left.shape[0]} px, right {right.shape[1]}x{right.shape[0]} px")
        size = (left.shape[1], left.shape[0])
        view = StereoView(name, detector(left), detector(right))
        views.append(view)
        if view.left is not None and view.right is not None:
            sharp = min(sharpness(left, view.left), sharpness(right, view.right))
            candidates.append(Candidate(view, sharp, pose_descriptor(view.left, board, size)))
    if size is None:
        raise InputError("the source holds no frames")
    return candidates, views, size


def calibrate(source: str | Path, board: BoardSpec, options: WorkflowOptions = WorkflowOptions()) -> CalibrationRun:
    """Calibrate the stereo rig that recorded ``source``.

    Raises:
        InputError: unreadable images, unpaired left/right files, differing image sizes.
        CalibrationError: no board found, too few usable views, a solve that fails.
    """
    source = Path(source)
    if not source.exists():
        raise InputError(f"{source}: no such file or folder")
    warnings: list[str] = []
    selection: dict = {"source": "pairs"}
    if is_pair_folder(source):
        pairs = list_pairs(source)
        candidates, views, size = _detect_all(iter_pair_images(pairs), BoardDetector(board), board,
                                              len(pairs), options.progress, "detecting")
        if len(views) > options.max_views:
            chosen = {v.name for v in select_views(candidates, options.max_views)}
            views = [v for v in views if v.name in chosen]
        selection.update(pairs=len(pairs), chosen=len(views))
    else:
        recording = open_source(source, options.layout)
        every = options.every or max(1, recording.frame_count // TARGET_CANDIDATES)
        skipped: list[str] = []
        frames = iter_recording(recording, every, skipped)
        total = len(range(0, recording.frame_count, every))
        candidates, all_views, size = _detect_all(frames, BoardDetector(board, fast=True), board, total,
                                                  options.progress, "scanning")
        views = select_views(candidates, options.max_views)
        if not views:
            views = all_views  # let the solver say that no board was found
        warnings += [f"skipped undecodable frame: {r}" for r in skipped]
        selection = {"source": "recording", "layout": recording.layout, "frames": recording.frame_count,
                     "every": every, "examined": len(all_views), "with_board": len(candidates),
                     "chosen": len(views), "skipped": len(skipped)}
    solution = solve_stereo(views, board, size, options.solve)
    report = build_report(solution, board, source=str(source))
    report["selection"] = selection
    report["warnings"] += warnings
    return CalibrationRun(solution, report)
