"""docs/benchmarks.md is generated from benchmarks/results/*.json (benchmarks/build_docs.py): the
checked-in page must be what the builder writes from the checked-in results, and stay short."""
from __future__ import annotations

import importlib.util
import json

from tests.conftest import REPO

RESULTS = REPO / "benchmarks" / "results"


def _builder():
    spec = importlib.util.spec_from_file_location("build_docs", REPO / "benchmarks" / "build_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_page_is_what_the_builder_writes():
    built = _builder().build()
    page = (REPO / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    assert page == built, "docs/benchmarks.md is generated: edit benchmarks/results/*.json or rerun the " \
                          "benchmark, then run python3 benchmarks/build_docs.py"


def test_the_page_is_at_most_400_lines():
    builder = _builder()
    assert builder.MAX_LINES == 400
    assert len(builder.build().splitlines()) <= 400


def test_every_result_names_its_machine_cpu_date_and_command():
    paths = sorted(RESULTS.glob("*.json"))
    assert paths
    for path in paths:
        r = json.loads(path.read_text(encoding="utf-8"))
        assert r["name"] == path.stem
        for key in ("machine", "cpu", "date", "command", "figures"):
            assert r.get(key), f"{path.name} has no {key}"


def test_every_result_lands_in_a_section():
    builder = _builder()
    names = [p.stem for p in RESULTS.glob("*.json")]
    assert [n for n in names if builder._section_of(n) == builder.OTHER] == []
