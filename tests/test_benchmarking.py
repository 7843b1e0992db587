"""The results files benchmarks write (endostereo.benchmarking.write_result and record_results)."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from endostereo.benchmarking import parse_tables, read_results, record_results, write_result


def test_write_result_writes_what_reads_back(tmp_path):
    figures = {"rounds": [{"round": 1, "s/frame": 8.52}, {"round": 2, "s/frame": np.float32(7.5)}],
               "median speed-up": "4.89x", "runs": np.int64(5)}
    path = write_result("speed", figures, "python3 benchmarks/x.py --rounds 5", tmp_path, about="What it measures.")
    assert path == tmp_path / "speed.json"
    result = json.loads(path.read_text(encoding="utf-8"))
    assert result["figures"] == {"rounds": [{"round": 1, "s/frame": 8.52}, {"round": 2, "s/frame": 7.5}],
                                 "median speed-up": "4.89x", "runs": 5}
    assert result["name"] == "speed" and result["command"] == "python3 benchmarks/x.py --rounds 5"
    assert result["about"] == "What it measures."
    for key in ("machine", "cpu", "cpu_flags_of_note", "threads", "torch", "date"):
        assert key in result
    assert isinstance(result["cpu"], str) and result["cpu"]
    assert isinstance(result["cpu_flags_of_note"], list)
    assert result["date"][:4].isdigit() and result["date"][4] == "-"
    assert not list(tmp_path.glob("*.partial"))
    assert read_results(tmp_path) == [result]


def test_fields_record_figures_measured_elsewhere(tmp_path):
    path = write_result("old", {"s": 1.0}, "endostereo bench sttr", tmp_path, machine="AMD EPYC machine",
                        date="2026-12-17T06:55", title="Every size")
    result = json.loads(path.read_text(encoding="utf-8"))
    assert (result["machine"], result["date"], result["title"]) == ("AMD EPYC machine", "2026-12-17T06:55", "Every size")


@pytest.mark.parametrize("bad, words", [({"a": {1, 2}}, "'figures.a' is a set"),
                                        ({"rows": [{"x": object()}]}, "'figures.rows[0].x' is a object"),
                                        ({"a": float("nan")}, "'figures.a' is nan")])
def test_a_figure_json_cannot_hold_is_refused_by_name(tmp_path, bad, words):
    with pytest.raises(TypeError, match="JSON cannot hold") as err:
        write_result("bad", bad, "cmd", tmp_path)
    assert words in str(err.value)
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_names_stay_inside_the_results_folder(tmp_path):
    with pytest.raises(ValueError, match="result name"):
        write_result("../elsewhere", {}, "cmd", tmp_path)


def test_printed_tables_become_figures():
    text = ("warming up\n"
            "inference, 640x512; Intel Xeon\n"
            "| round | endostereo s | speed-up |\n|---|---|---|\n| 1 | 8.52 | 4.38x |\n| 2 | nan | |\n"
            "\nspeed-up per round: median 4.4x\n"
            "\nMatchers through the same fusion\n"
            "        case |  matcher |  acc med mm\n       case0 |     sgbm |        0.64\n        mean |     sgbm\n")
    figures = parse_tables(text)
    assert figures["inference, 640x512; Intel Xeon"] == [{"round": 1, "endostereo s": 8.52, "speed-up": "4.38x"},
                                                         {"round": 2, "endostereo s": "nan", "speed-up": None}]
    assert figures["Matchers through the same fusion"] == [{"case": "case0", "matcher": "sgbm", "acc med mm": 0.64},
                                                           {"case": "mean", "matcher": "sgbm"}]
    assert figures["notes"] == ["speed-up per round: median 4.4x"]


def test_record_results_writes_what_main_printed(tmp_path, monkeypatch, capsys):
    def main():
        assert sys.argv[1:] == ["--runs", "2"]  # --results-name is taken out before main parses
        print("| N | s |\n|---|---|\n| 512 | 0.0024 |")

    monkeypatch.setattr(sys, "argv", ["benchmarks/demo.py", "--runs", "2", "--results-name", "demo_run"])
    path = record_results(main, "demo", tmp_path)
    assert path == tmp_path / "demo_run.json"
    result = json.loads(path.read_text(encoding="utf-8"))
    assert result["figures"] == {"table 1": [{"N": 512, "s": 0.0024}]}
    assert result["command"] == "python3 benchmarks/demo.py --runs 2 --results-name demo_run"
    assert "| 512 | 0.0024 |" in capsys.readouterr().out  # still printed

    monkeypatch.setattr(sys, "argv", ["benchmarks/demo.py", "--runs", "2", "--results-name="])
    assert record_results(main, "demo", tmp_path) is None
    assert [p.name for p in tmp_path.iterdir()] == ["demo_run.json"]


def test_a_rerun_keeps_the_earlier_results_title_and_description(tmp_path, monkeypatch):
    def main():
        print("| N | s |\n|---|---|\n| 512 | 0.0030 |")

    write_result("demo", {"t": [{"N": 512, "s": 0.0024}]}, "python3 benchmarks/demo.py", tmp_path,
                 about="640 x 512, 2 threads, fresh processes", title="Every size")
    monkeypatch.setattr(sys, "argv", ["benchmarks/demo.py"])
    result = json.loads(record_results(main, "demo", tmp_path).read_text(encoding="utf-8"))
    assert (result["title"], result["about"]) == ("Every size", "640 x 512, 2 threads, fresh processes")
    assert result["figures"] == {"table 1": [{"N": 512, "s": 0.003}]}


def test_record_results_writes_nothing_when_main_fails(tmp_path, monkeypatch):
    def main():
        print("| N | s |\n|---|---|\n| 512 | 0.0024 |")
        raise SystemExit("no kernel here")

    monkeypatch.setattr(sys, "argv", ["benchmarks/demo.py"])
    with pytest.raises(SystemExit):
        record_results(main, "demo", tmp_path)
    assert not list(tmp_path.iterdir())


def test_the_cuda_check_stops_at_once_with_a_clear_message_without_a_gpu(tmp_path):
    import subprocess
    from pathlib import Path

    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA GPU is present: the check would run")
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "cuda_check.sh"
    done = subprocess.run(["bash", str(script), str(tmp_path / "published")], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert done.returncode == 2
    assert "no CUDA GPU is present" in done.stderr and "Nothing was measured" in done.stderr
    assert not any(tmp_path.iterdir()), "nothing is written"
