"""Batch reconstruction on a real local Ray cluster (2 CPUs, started once for the module).

Cases are tiny synthetic recordings (160x128, SGBM, no Rerun recording) so the tests spend their
time on Ray's scheduling, retries and resume rather than on matching.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import time
from pathlib import Path

import psutil
import pytest

from endostereo.batch import BATCH_NAME, BatchOptions, BatchProgress, collect_cases, run_batch
from endostereo.batch.cluster import connect
from endostereo.batch.worker import INPUT_ERROR_NOT_RETRIED, is_input_error
from endostereo.cli import main
from endostereo.errors import CalibrationError, EndostereoError, InputError
from endostereo.synth.recording import SynthConfig, write_recording

SIZE = (160, 128)
LONG_FRAMES = 40
# The kill test looks at progress every 20 ms: the case's 40 frames take far longer than one look
# (at the default half second a fast machine could finish the case between two looks).
KILL_POLL_S = 0.02
FAST = {"matcher": "sgbm", "rerun": "off"}


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray for the whole module; afterwards, none of its processes may be left."""
    with connect("local", num_cpus=2, num_gpus=0) as cluster:
        ray_processes = psutil.Process().children(recursive=True)
        assert cluster.cpus == 2 and cluster.started_here
        yield cluster
    gone, alive = psutil.wait_procs(ray_processes, timeout=30)
    assert not alive, f"Ray left processes behind: {[(p.pid, p.name()) for p in alive]}"


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    """archive/case_a, case_b (3 frames each), case_bad (left.mp4 truncated), long (40 frames)."""
    root = tmp_path_factory.mktemp("archive")
    for name, seed, frames in (("case_a", 1, 3), ("case_b", 2, 3), ("case_bad", 3, 3), ("long", 4, LONG_FRAMES)):
        write_recording(root / name, SynthConfig(size=SIZE, frames=frames, seed=seed, motion="static"), progress=False)
    video = root / "case_bad" / "left.mp4"
    (root / "case_bad.left.mp4").write_bytes(video.read_bytes())  # the intact video, to repair it later
    video.write_bytes(video.read_bytes()[:2000])  # cut inside the header: no frame can be decoded
    return root


def _batch_json(out: Path) -> dict:
    data = json.loads((out / BATCH_NAME).read_text())
    data["by_name"] = {c["name"]: c for c in data["cases"]}
    return data


def _written(case_out: Path) -> dict[str, int]:
    """mtime (ns) of every file a case wrote."""
    return {str(p.relative_to(case_out)): p.stat().st_mtime_ns for p in sorted(case_out.rglob("*")) if p.is_file()}


def test_corrupt_case_is_reported_and_rerun_redoes_nothing(ray_cluster, archive, tmp_path, capsys):
    out = tmp_path / "results"
    cases = tmp_path / "cases.txt"
    cases.write_text(f"# the archive\n{archive}/case_a\n{archive}/case_b   # second\n\n{archive}/case_bad\n")
    argv = ["reconstruct", str(cases), "--out", str(out), "--ray", "--retries", "1", "--quiet", *sum(
        ([f"--{k}", v] for k, v in FAST.items()), [])]

    assert main(argv) == 1  # one case failed
    printed = capsys.readouterr().out
    assert "2/3 cases complete" in printed and "case_bad" in printed
    first = _batch_json(out)
    assert first["status"] == "complete"
    assert first["totals"]["complete"] == 2 and first["totals"]["failed"] == 1
    for name in ("case_a", "case_b"):
        case = first["by_name"][name]
        assert case["status"] == "complete" and case["error"] is None and not case["already_complete"]
        assert case["frames"] == {"selected": 3, "done": 3, "skipped": 0}
        assert case["frames_this_run"] == 3 and case["seconds"] > 0
        assert [a["outcome"] for a in case["attempts"]] == ["complete"]
        assert json.loads((out / name / "report.json").read_text())["status"] == "complete"
    bad = first["by_name"]["case_bad"]
    assert bad["status"] == "failed"
    assert "case_bad/left.mp4" in bad["error"] and "InputError" in bad["error"]
    # An input error: one attempt despite --retries 1, and batch.json says why.
    assert [a["outcome"] for a in bad["attempts"]] == [bad["error"]]
    assert bad["not_retried"] == INPUT_ERROR_NOT_RETRIED and "input error" in bad["not_retried"]
    assert "Traceback" in bad["traceback"]
    before = {name: _written(out / name) for name in ("case_a", "case_b")}
    assert all(any(f.startswith("depth/") for f in files) for files in before.values())

    time.sleep(0.05)  # a rewritten file would get a later mtime
    assert main(argv) == 1
    second = _batch_json(out)
    for name in ("case_a", "case_b"):
        case = second["by_name"][name]
        assert case["status"] == "complete" and case["already_complete"]
        assert case["frames_this_run"] == 0 and case["attempts"] == []
        assert _written(out / name) == before[name], f"{name} was written again"
    assert second["by_name"]["case_bad"]["error"] == bad["error"]
    assert second["totals"]["frames_this_run"] == 0

    # Once the bad case is repaired, the same command runs only it.
    truncated = (archive / "case_bad" / "left.mp4").read_bytes()
    shutil.copy(archive / "case_bad.left.mp4", archive / "case_bad" / "left.mp4")
    try:
        assert main(argv) == 0
        third = _batch_json(out)
        assert third["by_name"]["case_bad"]["status"] == "complete"
        assert third["by_name"]["case_bad"]["frames_this_run"] == 3
        assert third["totals"]["already_complete"] == 2 and third["totals"]["frames_this_run"] == 3
        assert all(_written(out / name) == before[name] for name in ("case_a", "case_b"))
    finally:
        (archive / "case_bad" / "left.mp4").write_bytes(truncated)


def test_killed_worker_is_retried_and_the_case_resumes(ray_cluster, archive, tmp_path):
    out = tmp_path / "results"
    killed: list[int] = []

    def kill_once(progress: BatchProgress) -> None:
        attempt = progress.attempts.get("long")
        if not killed and attempt is not None and attempt["frames"] >= 1:
            assert attempt["pid"] != os.getpid()
            os.kill(attempt["pid"], signal.SIGKILL)
            killed.append(attempt["pid"])

    summary = run_batch([archive / "long"], out, FAST, BatchOptions(retries=2, progress=False, poll_s=KILL_POLL_S),
                        on_progress=kill_once)

    assert killed, "the case finished before the test could kill its worker"
    (case,) = summary.cases
    assert case.status == "complete" and case.error is None
    first, *later = case.attempts
    assert first["pid"] == killed[0] and first["outcome"] == "worker lost" and first["frames"] >= 1
    assert later[-1]["outcome"] == "complete" and later[-1]["pid"] != killed[0]
    report = json.loads((out / "long" / "report.json").read_text())
    assert report["status"] == "complete" and report["frames"]["done"] == LONG_FRAMES
    # The retry resumed: frames the killed attempt journaled were not computed again.
    assert report["frames"]["done_before"] >= first["frames"]
    assert report["frames"]["done_this_run"] == LONG_FRAMES - report["frames"]["done_before"]
    # Frames computed over the attempts as each reported them; a frame the killed worker finished
    # after its last report is redone by the retry and counted once.
    assert case.frames_this_run == first["frames"] + report["frames"]["done_this_run"]
    assert _batch_json(out)["by_name"]["long"]["attempts"][0]["outcome"] == "worker lost"


def test_unreadable_video_fails_after_one_attempt(ray_cluster, archive, tmp_path):
    case_dir = tmp_path / "garbage"
    shutil.copytree(archive / "case_a", case_dir)  # its calibration is valid
    video = (case_dir / "left.mp4").resolve()
    video.write_bytes(b"this is not a video\n" * 500)
    out = tmp_path / "results"

    summary = run_batch([case_dir], out, FAST, BatchOptions(retries=2, progress=False))

    (case,) = summary.cases
    assert case.status == "failed" and summary.totals["failed"] == 1
    assert case.error.startswith("InputError: ") and str(video) in case.error
    assert case.not_retried == INPUT_ERROR_NOT_RETRIED
    assert len(case.attempts) == 1 and case.attempts[0]["outcome"] == case.error  # not 3, although retries=2
    written = _batch_json(out)["by_name"]["garbage"]
    assert written["not_retried"] == INPUT_ERROR_NOT_RETRIED and len(written["attempts"]) == 1


def test_crash_is_retried(ray_cluster, archive, tmp_path, monkeypatch):
    from endostereo.batch import runner

    marker = tmp_path / "crashed_once"

    def crash_first_attempt(video_dir, out_dir, name, overrides, overwrite, monitor):
        """run_case, with the pipeline raising a RuntimeError in the first attempt (runs on a worker)."""
        import endostereo.pipeline as pipeline
        from endostereo.batch.worker import run_case

        if marker.exists():
            return run_case(video_dir, out_dir, name, overrides, overwrite, monitor)
        marker.touch()

        def crash(*args, **kwargs):
            raise RuntimeError("simulated crash")

        real, pipeline.reconstruct = pipeline.reconstruct, crash
        try:
            return run_case(video_dir, out_dir, name, overrides, overwrite, monitor)
        finally:
            pipeline.reconstruct = real

    monkeypatch.setattr(runner, "run_case", crash_first_attempt)
    summary = run_batch([archive / "case_a"], tmp_path / "results", FAST, BatchOptions(retries=2, progress=False))

    assert marker.exists(), "the first attempt did not run the crashing task"
    (case,) = summary.cases
    assert case.status == "complete" and case.error is None and case.not_retried is None
    assert [a["outcome"] for a in case.attempts] == ["RuntimeError: simulated crash", "complete"]
    assert case.frames == {"selected": 3, "done": 3, "skipped": 0}

    # Without retries the crash is final, but it is not called an input error.
    marker.unlink()
    summary = run_batch([archive / "case_b"], tmp_path / "results", FAST, BatchOptions(retries=0, progress=False))
    (case,) = summary.cases
    assert case.status == "failed" and case.error == "RuntimeError: simulated crash" and case.not_retried is None
    assert len(case.attempts) == 1


def test_which_failures_are_input_errors():
    from ray.exceptions import RayTaskError, WorkerCrashedError

    class BadVideo(InputError):
        pass

    assert all(is_input_error(e) for e in (InputError("x"), CalibrationError("x"), BadVideo("x")))
    assert not any(is_input_error(e) for e in (RuntimeError("x"), ValueError("x"), OSError("x"),
                                               EndostereoError("viewer missing"), WorkerCrashedError()))
    # Ray wraps what a task raises; the wrapped error decides.
    wrapped = RayTaskError("run_case", "Traceback ...", CalibrationError("no calibration"))
    assert is_input_error(wrapped) and is_input_error(wrapped.as_instanceof_cause())
    assert not is_input_error(RayTaskError("run_case", "Traceback ...", RuntimeError("crash")))


def test_collect_cases_globs_lists_and_names(tmp_path):
    for folder in ("d1/keyframe_1", "d2/keyframe_1", "d2/keyframe_2", "other/solo", "res/ignored"):
        (tmp_path / folder).mkdir(parents=True)
    listing = tmp_path / "lists" / "cases.txt"
    listing.parent.mkdir()
    listing.write_text("../other/solo  # relative to the list\n# a comment\n\n")
    cases = collect_cases([str(tmp_path / "d*" / "keyframe_*"), str(listing), str(tmp_path / "d1" / "keyframe_1"),
                           str(tmp_path / "*")], tmp_path / "res")
    names = [c.name for c in cases]
    # Clashing folder names get their parent; duplicates are dropped; OUT's own folders are not cases.
    assert names[:4] == ["d1/keyframe_1", "d2/keyframe_1", "keyframe_2", "solo"]
    assert set(names[4:]) == {"d1", "d2", "lists", "other"}
    assert cases[0].out_dir == (tmp_path / "res" / "d1" / "keyframe_1").resolve()
    assert all(c.video_dir.is_absolute() for c in cases)

    with pytest.raises(InputError, match="matches no folder"):
        collect_cases([str(tmp_path / "nothing*")], tmp_path / "res")
    with pytest.raises(InputError, match="does not exist"):
        collect_cases([str(tmp_path / "missing")], tmp_path / "res")
    listing.write_text("# nothing\n")
    with pytest.raises(InputError, match="names no case"):
        collect_cases([str(listing)], tmp_path / "res")


def test_cli_refuses_batches_it_cannot_run(archive, tmp_path, capsys):
    # Both are refused before Ray starts.
    assert main(["reconstruct", str(archive / "case_a"), str(archive / "case_b")]) == 2
    assert "needs --out" in capsys.readouterr().err
    assert main(["reconstruct", str(archive / "case_a"), "--out", str(tmp_path), "--ray", "--rerun", "spawn"]) == 2
    assert "--rerun spawn" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reconstruct", "--help"])
    assert "--ray [ADDRESS]" in capsys.readouterr().out


@pytest.mark.parametrize(("options", "message"), [
    (BatchOptions(retries=-1), "--retries must be >= 0"),
    (BatchOptions(cpus_per_case=0), "--cpus-per-case must be positive"),
    (BatchOptions(poll_s=0), "poll_s must be positive"),
])
def test_run_batch_refuses_bad_options(archive, tmp_path, options, message):
    with pytest.raises(InputError, match=message):
        run_batch([archive / "case_a"], tmp_path / "out", FAST, options)
    assert not (tmp_path / "out" / BATCH_NAME).exists()


def test_resources_per_case(ray_cluster):
    import ray

    from endostereo.batch.cluster import ClusterInfo, fits, gpus_per_case

    with_gpus = ClusterInfo("auto", nodes=2, cpus=64, gpus=4, started_here=False)
    assert gpus_per_case(None, with_gpus, "auto") == 1.0  # a GPU per case when there are GPUs
    assert gpus_per_case(None, with_gpus, "cpu") == 0.0
    assert gpus_per_case(0.5, with_gpus, "auto") == 0.5
    assert gpus_per_case(None, ray_cluster, "cuda") == 0.0  # the test cluster has none
    with pytest.raises(InputError, match="no GPU"):
        gpus_per_case(1, ray_cluster, "auto")
    assert fits(ray, {"CPU": 2.0, "GPU": 0.0}) and not fits(ray, {"CPU": 3.0}) and not fits(ray, {"CPU": 1.0, "GPU": 1.0})


def test_local_ray_talks_on_loopback_only(ray_cluster):
    import ray

    host = ray.get_runtime_context().gcs_address.rsplit(":", 1)[0]
    assert host == "127.0.0.1", f"a local Ray must use loopback, it uses {host}"
    assert all(node["NodeManagerAddress"] == "127.0.0.1" for node in ray.nodes())
