"""Robustness of ``endostereo reconstruct``: bad input fails early naming the file, corrupt frames,
--strict, interruption and resume (exception in a sink, Ctrl-C, a killed process), frame
ranges, the progress bar, and the threads that keep the matcher busy."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from endostereo.cli import main
from endostereo.errors import InputError
from endostereo.io.exr import read_exr
from endostereo.io.ply import read_mesh_ply
from endostereo.matching import SgbmMatcher
from endostereo.pipeline import ReconstructSettings, is_complete, reconstruct
from endostereo.synth.recording import SynthConfig, write_recording
from tests.test_io_video_dir import _zero_jpeg, save_calibration, write_video

REPO = Path(__file__).resolve().parent.parent
W, H = 160, 128


def textured_video_case(folder: Path, frames: int = 5, right_frames: int | None = None) -> Path:
    """left.avi / right.avi (MJPG) of a random texture 5 px apart, moving 2 px per frame."""
    rng = np.random.default_rng(0)
    texture = cv2.resize(rng.integers(0, 255, (H // 2, (W + 60) // 2, 3)).astype(np.uint8), (W + 60, H))
    left = [texture[:, 2 * i + 10:2 * i + 10 + W] for i in range(frames)]
    right = [texture[:, 2 * i + 15:2 * i + 15 + W] for i in range(right_frames or frames)]
    folder.mkdir(parents=True, exist_ok=True)
    write_video(folder / "left.avi", left)
    write_video(folder / "right.avi", right)
    save_calibration(folder, (W, H))
    return folder


@pytest.fixture(scope="module")
def synth_case(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("synth") / "case"
    write_recording(folder, SynthConfig(size=(W, H), frames=5, seed=11, motion="static", instruments=0), progress=False)
    return folder


def settings(case: Path, **kw) -> ReconstructSettings:
    return ReconstructSettings.load(case, **{"matcher": "sgbm", "rerun": "off", "progress": False, **kw})


@pytest.fixture(scope="module")
def reference(synth_case, tmp_path_factory) -> Path:
    """An uninterrupted run, to compare resumed runs with."""
    out = tmp_path_factory.mktemp("reference") / "out"
    reconstruct(synth_case, out, settings(synth_case))
    return out


def assert_same_result(out: Path, ref: Path, frames: range = range(5)) -> None:
    for i in frames:
        a, b = read_exr(out / "depth" / f"{i:06d}.exr"), read_exr(ref / "depth" / f"{i:06d}.exr")
        assert np.array_equal(np.isnan(a), np.isnan(b)) and np.allclose(a, b, equal_nan=True), i
    va, vb = (read_mesh_ply(p / "mesh.ply").vertices for p in (out, ref))
    assert va.shape == vb.shape
    order = lambda v: v[np.lexsort(v.T[::-1])]  # noqa: E731 - vertex order is Open3D's business
    assert np.allclose(order(va), order(vb), atol=1e-5)
    assert is_complete(out)


# -- bad input ----------------------------------------------------------------------------
def run_cli(args: list[str], capsys) -> tuple[int, str]:
    code = main(["reconstruct", *args, "--matcher", "sgbm", "--rerun", "off", "--quiet"])
    return code, capsys.readouterr().err


def test_no_calibration(tmp_path, capsys):
    case = textured_video_case(tmp_path / "c")
    (case / "endoscope_calibration.yaml").unlink()
    code, err = run_cli([str(case)], capsys)
    assert code == 2 and "no calibration in" in err and str(case) in err


def test_image_size_differs_from_calibration(tmp_path, capsys):
    case = textured_video_case(tmp_path / "c")
    (case / "endoscope_calibration.yaml").unlink()
    save_calibration(case, (2 * W, 2 * H), fmt="endostereo")
    code, err = run_cli([str(case)], capsys)
    assert code == 2 and f"left.avi, right.avi frames are {W}x{H} px" in err and f"{2 * W}x{2 * H}" in err


def test_unequal_frame_counts(tmp_path, capsys):
    code, err = run_cli([str(textured_video_case(tmp_path / "c", frames=5, right_frames=3))], capsys)
    assert code == 2 and "unequal frame counts" in err and "left.avi has 5 frames" in err and "right.avi has 3" in err


def test_unreadable_video(tmp_path, capsys):
    case = textured_video_case(tmp_path / "c")
    (case / "left.avi").write_bytes(os.urandom(4096))
    code, err = run_cli([str(case)], capsys)
    assert code == 2 and "left.avi" in err and "cannot be opened as a video" in err
    assert not (case / "endostereo").exists()  # failed before writing anything


def test_corrupt_frame_is_reported_and_skipped(tmp_path, capsys):
    case = textured_video_case(tmp_path / "c")
    _zero_jpeg(case / "right.avi", 2)
    code, err = run_cli([str(case)], capsys)
    assert code == 0 and "skipping frame 2: right.avi: frame 2 cannot be decoded" in err
    report = json.loads((case / "endostereo" / "report.json").read_text())
    assert report["status"] == "complete"
    assert list(report["frames"]["skipped"]) == ["2"] and report["frames"]["done"] == 4
    assert sorted(p.name for p in (case / "endostereo" / "depth").iterdir()) == [
        "000000.exr", "000001.exr", "000003.exr", "000004.exr"]


def test_strict_makes_a_corrupt_frame_fatal(tmp_path, capsys):
    case = textured_video_case(tmp_path / "c")
    _zero_jpeg(case / "left.avi", 2)
    code, err = run_cli([str(case), "--strict"], capsys)
    assert code == 2 and "left.avi: frame 2 cannot be decoded" in err and "--strict" in err
    out = case / "endostereo"
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "failed" and report["frames"]["done"] == 2
    assert (out / "depth" / "000001.exr").is_file() and (out / "mesh.ply").is_file()


def test_previous_run_needs_resume_or_overwrite(synth_case, reference, capsys):
    code = main(["reconstruct", str(synth_case), "--out", str(reference), "--matcher", "sgbm", "--quiet"])
    assert code == 2 and "--resume" in capsys.readouterr().err
    with pytest.raises(InputError, match=r"settings differ .*voxel_size_mm: 0.5 -> 1.0"):
        reconstruct(synth_case, reference, settings(synth_case, resume=True, voxel_size_mm=1.0))
    # A run of another matcher (e.g. the default of an earlier version) says how to continue it.
    with pytest.raises(InputError, match=r"differ from the previous run \(confidence_threshold: 0.0 -> 0.2, matcher: 'sgbm' -> 'sttr\+sgbm'\) "
                                         r"\(pass --matcher sgbm to continue the previous run\)"):
        reconstruct(synth_case, reference, settings(synth_case, resume=True, matcher="sttr+sgbm"))


def test_a_run_of_an_earlier_version_resumes_only_as_it_was_made(synth_case, reference, tmp_path):
    """A report written before --sttr-max-width, --sttr-scales and --sttr-refine existed: an STTR
    run then matched at full size, at one size, unrefined."""
    import shutil

    out = tmp_path / "earlier"
    shutil.copytree(reference, out)
    report = json.loads((out / "report.json").read_text())
    fingerprint = report["settings_fingerprint"]
    fingerprint["matcher"] = "sttr"
    fingerprint["confidence_threshold"] = 0.2
    fingerprint.pop("sttr_max_width", None)
    fingerprint.pop("sttr_scales", None)
    (out / "report.json").write_text(json.dumps(report))
    with pytest.raises(InputError, match=r"\(sttr_max_width: 0 -> 1024, sttr_refine: 0 -> 3, sttr_scales: \[1.0\] -> "
                                         r"\[1.0, 0.75, 0.5\]\) \(pass --sttr-max-width 0 --sttr-refine 0 --sttr-scales 1 "
                                         r"to continue the previous run\)"):
        reconstruct(synth_case, out, settings(synth_case, resume=True, matcher="sttr"))
    # A run made with --sttr-max-width and --sttr-scales but before --sttr-refine: only the
    # refinement is named.
    fingerprint["sttr_max_width"] = 1024
    fingerprint["sttr_scales"] = [1.0, 0.75, 0.5]
    (out / "report.json").write_text(json.dumps(report))
    with pytest.raises(InputError, match=r"\(sttr_refine: 0 -> 3\) \(pass --sttr-refine 0 to"):
        reconstruct(synth_case, out, settings(synth_case, resume=True, matcher="sttr"))
    # What the message says continues it (every frame is done, so nothing is matched again).
    assert main(["reconstruct", str(synth_case), "--out", str(out), "--matcher", "sttr", "--resume",
                 "--sttr-refine", "0", "--rerun", "off", "--quiet"]) == 0


# -- interruption and resume --------------------------------------------------------------
class FailAt:
    """A sink that raises ``error`` when frame ``index`` arrives."""

    def __init__(self, index: int, error: BaseException) -> None:
        self.index, self.error = index, error

    def on_start(self, meta): pass

    def on_frame(self, result):
        if result.index == self.index and not result.replayed:
            raise self.error

    def on_partial_mesh(self, index, mesh): pass

    def on_finish(self, summary): pass


def test_a_crash_keeps_what_was_written_and_resume_gives_the_same_result(synth_case, reference, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="disk on fire"):
        reconstruct(synth_case, out, settings(synth_case), sinks=[FailAt(3, RuntimeError("disk on fire"))])
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "failed" and "disk on fire" in report["error"]
    done = [json.loads(l)["index"] for l in (out / "frames.jsonl").read_text().splitlines()]
    # The journal records frames once their files are written; the failing sink runs behind.
    assert done[:3] == [0, 1, 2] and done == list(range(len(done))) and (out / "mesh.ply").is_file()
    summary = reconstruct(synth_case, out, settings(synth_case, resume=True))
    assert summary.report["frames"]["done_before"] == len(done)
    assert summary.report["frames"]["done_this_run"] == 5 - len(done)
    assert_same_result(out, reference)
    # A finished run resumed again returns at once.
    again = reconstruct(synth_case, out, settings(synth_case, resume=True))
    assert again.frames_done == [0, 1, 2, 3, 4] and len(again.mesh.vertices) > 0


# The child gets Python's own Ctrl-C handler whatever the test process inherited: a process
# started with SIGINT ignored (as earlier tests in a session can leave it) would never see it.
SLOW_MATCHER_CLI = """
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
from endostereo.matching import SgbmMatcher
import endostereo.pipeline.runner as runner
class Slow(SgbmMatcher):
    def match(self, left, right):
        time.sleep(0.5)
        return super().match(left, right)
runner.build_matcher = lambda settings, rect, wrap=None: Slow(0, 48)
from endostereo.cli import main
sys.exit(main(["reconstruct", sys.argv[1], "--out", sys.argv[2], "--matcher", "sgbm", "--rerun", "off", "--quiet"]))
"""


def _wait_for_journal(proc: subprocess.Popen, journal: Path, lines: int) -> None:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.is_file() and len(journal.read_text().splitlines()) >= lines:
            return
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be interrupted"


def test_ctrl_c_keeps_what_was_written(synth_case, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", SLOW_MATCHER_CLI, str(synth_case), str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_journal(proc, out / "frames.jsonl", 1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted; everything written so far is kept" in err
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "interrupted" and 1 <= report["frames"]["done"] < 5
    assert (out / "mesh.ply").is_file() and (out / "trajectory.txt").is_file()
    assert (out / "depth" / "000000.exr").is_file()


# The matcher is what paces the journal: a slow caller sink has a thread of its own and would not.
SLOW_RUN = """
import sys, time
from endostereo.pipeline import ReconstructSettings, reconstruct
def slow(matcher):
    match = matcher.match
    def slow_match(left, right):
        time.sleep(0.5)
        return match(left, right)
    matcher.match = slow_match
    return matcher
s = ReconstructSettings.load(sys.argv[1], matcher="sgbm", rerun="off", progress=False)
reconstruct(sys.argv[1], sys.argv[2], s, wrap_matcher=slow)
"""


def test_a_killed_process_resumes_to_the_same_result(synth_case, reference, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", SLOW_RUN, str(synth_case), str(out)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = out / "frames.jsonl"
    try:
        _wait_for_journal(proc, journal, 2)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert json.loads((out / "report.json").read_text())["status"] == "running"
    assert not (out / "mesh.ply").exists()
    done_before = len(journal.read_text().splitlines())
    assert 2 <= done_before < 5
    summary = reconstruct(synth_case, out, settings(synth_case, resume=True))
    assert summary.report["frames"]["done_before"] == done_before
    assert_same_result(out, reference)


# -- frame range, progress, threads -------------------------------------------------------
def test_start_end_every(synth_case, tmp_path):
    summary = reconstruct(synth_case, tmp_path / "out", settings(synth_case, start=1, end=5, every=2))
    assert summary.frames_done == [1, 3]
    assert sorted(p.name for p in (tmp_path / "out" / "depth").iterdir()) == ["000001.exr", "000003.exr"]
    assert summary.times_s[3] == pytest.approx(3 / 25.0)
    with pytest.raises(InputError, match="selects no frame"):
        reconstruct(synth_case, tmp_path / "none", settings(synth_case, start=7))


def test_progress_bar_shows_rate_and_eta(synth_case, tmp_path, capsys):
    code = main(["reconstruct", str(synth_case), "--out", str(tmp_path / "out"), "--matcher", "sgbm",
                 "--rerun", "off", "--end", "3"])
    assert code == 0
    captured = capsys.readouterr()
    assert "reconstruct" in captured.err and "frame/s" in captured.err and "3/3" in captured.err
    assert "<" in captured.err  # tqdm's [elapsed<remaining] ETA
    assert "3/3 frames done" in captured.out


class TimedMatcher(SgbmMatcher):
    """SGBM that records when and on which thread it runs, and takes at least 0.2 s."""

    def __init__(self, log: list, **kw) -> None:
        super().__init__(**kw)
        self.log = log

    def match(self, left_rect, right_rect):
        t0 = time.monotonic()
        result = super().match(left_rect, right_rect)
        time.sleep(max(0.0, 0.2 - (time.monotonic() - t0)))
        self.log.append(("match", threading.current_thread().name, t0, time.monotonic()))
        return result


class TimedSink(FailAt):
    def __init__(self, log: list) -> None:
        super().__init__(-1, RuntimeError())
        self.log = log

    def on_frame(self, result):
        t0 = time.monotonic()
        time.sleep(0.15)
        self.log.append(("sink", threading.current_thread().name, t0, time.monotonic()))


def test_a_matcher_and_a_wrapper_for_the_settings_matchers_are_refused_together(synth_case, tmp_path):
    with pytest.raises(InputError, match="not both"):
        reconstruct(synth_case, tmp_path / "out", settings(synth_case), matcher=SgbmMatcher(0, 48),
                    wrap_matcher=lambda m: m)
    assert not (tmp_path / "out").exists()


def test_sinks_run_behind_the_matcher_on_their_own_thread(synth_case, tmp_path):
    log: list = []
    reconstruct(synth_case, tmp_path / "out", settings(synth_case), sinks=[TimedSink(log)],
                matcher=TimedMatcher(log, min_disparity_px=0, num_disparities=48))
    matches = [e for e in log if e[0] == "match"]
    sinks = [e for e in log if e[0] == "sink"]
    assert len(matches) == len(sinks) == 5
    assert {e[1] for e in matches} == {threading.main_thread().name}
    assert {e[1] for e in sinks} == {"endostereo-sink-0"}
    # While frame i was written, the matcher already worked on a later frame.
    overlaps = sum(any(m[2] < s[3] and s[2] < m[3] for m in matches[i + 1:]) for i, s in enumerate(sinks[:-1]))
    assert overlaps >= 3


def test_the_confidence_threshold_is_the_matchers_unless_given(tmp_path):
    case = tmp_path / "case"
    write_recording(case, SynthConfig(size=(160, 128), frames=1, seed=2), progress=False)
    assert ReconstructSettings.load(case).confidence_threshold == 0.2
    assert ReconstructSettings.load(case, matcher="sgbm").confidence_threshold == 0.0
    assert ReconstructSettings.load(case, matcher="sgbm", min_confidence=0.4).confidence_threshold == 0.4
    with pytest.raises(InputError, match="min-confidence"):
        ReconstructSettings.load(case, min_confidence=2.0).validate()
    with pytest.raises(InputError, match="speckle-size"):
        ReconstructSettings.load(case, speckle_size=-1).validate()
    # The flags reach the run and the report records what ran.
    out = tmp_path / "out"
    assert main(["reconstruct", str(case), "--out", str(out), "--matcher", "sgbm", "--speckle-size", "0",
                 "--rerun", "off", "--quiet"]) == 0
    settings = json.loads((out / "report.json").read_text())["settings"]
    assert settings["speckle_size"] == 0 and settings["confidence_threshold"] == 0.0
