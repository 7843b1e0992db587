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
    with pytest.raises(InputError, match=r"settings differ .*--voxel-size: 0.5 -> 1.0"):
        reconstruct(synth_case, reference, settings(synth_case, resume=True, voxel_size_mm=1.0))
    # Every setting that differs is named by its flag, with both values.
    with pytest.raises(InputError, match=r"differ from the previous run \(.*--matcher: 'sgbm' -> 'sttr\+sgbm'.*\); "
                                         r"use the same settings, or --overwrite"):
        reconstruct(synth_case, reference, settings(synth_case, resume=True, matcher="sttr+sgbm"))


def test_a_consensus_run_from_before_sgbms_working_size_is_refused_with_the_way_out(synth_case, reference, tmp_path):
    import shutil

    out = tmp_path / "earlier"
    shutil.copytree(reference, out)
    report = json.loads((out / "report.json").read_text())
    # The fingerprint a default consensus run had before SGBM's width was a setting.
    before = settings(synth_case, matcher="sttr+sgbm", sgbm_max_width=0).fingerprint()["matching"]
    assert "sgbm_max_width" not in before
    report["settings_fingerprint"]["matching"] = before
    (out / "report.json").write_text(json.dumps(report))
    # The run had SGBM at full size: the way out is the old value, named with its flag.
    with pytest.raises(InputError, match=r"; --sgbm-max-width: 0 -> 1024\); use the same settings, or --overwrite"):
        reconstruct(synth_case, out, settings(synth_case, resume=True, matcher="sttr+sgbm"))


def test_a_run_of_another_report_format_is_refused_with_the_way_out(synth_case, reference, tmp_path, capsys):
    import shutil

    out = tmp_path / "earlier"
    shutil.copytree(reference, out)
    report = json.loads((out / "report.json").read_text())
    report["version"] = 1
    report["versions"]["endostereo"] = "0.1.0"
    (out / "report.json").write_text(json.dumps(report))
    with pytest.raises(InputError, match=r"report format 1 \(made by endostereo 0.1.0\).*Finish that run with "
                                         r"endostereo 0.1.0, or start over here with --overwrite"):
        reconstruct(synth_case, out, settings(synth_case, resume=True))
    # A finished run of another format is not taken for this one's either.
    assert is_complete(out)
    with pytest.raises(InputError, match="report format 1"):
        reconstruct(synth_case, out, settings(synth_case, resume=True))
    # --overwrite starts over and writes this format.
    reconstruct(synth_case, out, settings(synth_case, overwrite=True))
    from endostereo.pipeline import REPORT_FORMAT_VERSION
    assert json.loads((out / "report.json").read_text())["version"] == REPORT_FORMAT_VERSION != 1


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
# The matcher matches frame 0 and then waits inside the match of frame 1 for the Ctrl-C (a
# sleep that SIGINT ends); had none come in two minutes, the run fails instead of going on.
SLOW_MATCHER_CLI = """
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
from endostereo.matching import SgbmMatcher
import endostereo.pipeline.runner as runner
class Slow(SgbmMatcher):
    calls = 0
    def match(self, left, right):
        Slow.calls += 1
        if Slow.calls > 1:
            time.sleep(120)
            raise RuntimeError("no Ctrl-C came")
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
    try:
        _wait_for_journal(proc, out / "frames.jsonl", 1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert proc.returncode == 130 and "interrupted; everything written so far is kept" in err
    report = json.loads((out / "report.json").read_text())
    # Frame 0 was written before the Ctrl-C; the match of frame 1 was under way and is dropped.
    assert report["status"] == "interrupted" and report["frames"]["done"] == 1
    assert (out / "mesh.ply").is_file() and (out / "trajectory.txt").is_file()
    assert (out / "depth" / "000000.exr").is_file()


# The matcher is what paces the journal (a slow caller sink has a thread of its own and would
# not): it matches frames 0 and 1, then waits inside the match of frame 2 for the kill; had none
# come in two minutes, the run fails instead of going on.
SLOW_RUN = """
import sys, time
from endostereo.pipeline import ReconstructSettings, reconstruct
def slow(matcher):
    match = matcher.match
    calls = []
    def slow_match(left, right):
        calls.append(1)
        if len(calls) > 2:
            time.sleep(120)
            raise RuntimeError("the process was not killed")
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
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
    assert json.loads((out / "report.json").read_text())["status"] == "running"
    assert not (out / "mesh.ply").exists()
    done_before = len(journal.read_text().splitlines())
    assert done_before == 2  # frames 0 and 1; the match of frame 2 was under way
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


#: How long one side of a handshake waits for the other before the test fails (instead of hanging).
HANDSHAKE_TIMEOUT_S = 60


class Handshakes:
    """Events between the matcher and a sink: ``matching[i]`` once the matcher has begun frame i,
    ``writing[i]`` once the sink has begun frame i, and what each side saw of the other."""

    def __init__(self, frames: int) -> None:
        self.matching = [threading.Event() for _ in range(frames)]
        self.writing = [threading.Event() for _ in range(frames)]
        self.log: list = []


class HandshakeMatcher(SgbmMatcher):
    """SGBM that, in frame i + 1, waits until the sink has begun frame i: it returns only if the
    sink writes a frame while the matcher works on the next one."""

    def __init__(self, shakes: Handshakes, **kw) -> None:
        super().__init__(**kw)
        self.shakes = shakes
        self.calls = 0

    def match(self, left_rect, right_rect):
        index, self.calls = self.calls, self.calls + 1
        self.shakes.matching[index].set()
        saw_sink = index == 0 or self.shakes.writing[index - 1].wait(HANDSHAKE_TIMEOUT_S)
        self.shakes.log.append(("match", index, threading.current_thread().name, saw_sink))
        return super().match(left_rect, right_rect)


class HandshakeSink(FailAt):
    """A sink that, in frame i, waits until the matcher has begun frame i + 1."""

    def __init__(self, shakes: Handshakes) -> None:
        super().__init__(-1, RuntimeError())
        self.shakes = shakes

    def on_frame(self, result):
        i = result.index
        self.shakes.writing[i].set()
        last = i + 1 == len(self.shakes.matching)
        saw_matcher = last or self.shakes.matching[i + 1].wait(HANDSHAKE_TIMEOUT_S)
        self.shakes.log.append(("sink", i, threading.current_thread().name, saw_matcher))


def test_a_matcher_and_a_wrapper_for_the_settings_matchers_are_refused_together(synth_case, tmp_path):
    with pytest.raises(InputError, match="not both"):
        reconstruct(synth_case, tmp_path / "out", settings(synth_case), matcher=SgbmMatcher(0, 48),
                    wrap_matcher=lambda m: m)
    assert not (tmp_path / "out").exists()


def test_sinks_run_behind_the_matcher_on_their_own_thread(synth_case, tmp_path):
    # Frame i's sink call and frame i + 1's match each wait for the other to begin: both return
    # only if the two run at the same time, on different threads. Run one after the other, the
    # first to wait would time out and the test fail.
    shakes = Handshakes(5)
    reconstruct(synth_case, tmp_path / "out", settings(synth_case), sinks=[HandshakeSink(shakes)],
                matcher=HandshakeMatcher(shakes, min_disparity_px=0, num_disparities=48))
    matches = [e for e in shakes.log if e[0] == "match"]
    sinks = [e for e in shakes.log if e[0] == "sink"]
    assert [e[1] for e in matches] == [e[1] for e in sinks] == [0, 1, 2, 3, 4]
    assert {e[2] for e in matches} == {threading.main_thread().name}
    assert {e[2] for e in sinks} == {"endostereo-sink-0"}
    # While frame i was written, the matcher already worked on frame i + 1.
    assert all(e[3] for e in matches + sinks), shakes.log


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
    assert settings["filtering"]["speckle_size"] == 0 and settings["filtering"]["confidence_threshold"] == 0.0
