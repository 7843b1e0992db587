"""Package-level behaviour: the CLI entry points and process defaults."""
from __future__ import annotations

import os
import subprocess
import sys


def _python(code: str, env: dict) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout.strip()


def test_import_sets_a_short_openmp_spin_unless_the_environment_sets_one():
    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"}
    assert _python("import endostereo, os; print(os.environ['GOMP_SPINCOUNT'])", env) == "10000"
    assert _python("import endostereo, os; print(os.environ['GOMP_SPINCOUNT'])", {**env, "GOMP_SPINCOUNT": "77"}) == "77"


def test_cli_help_lists_every_door():
    out = subprocess.run([sys.executable, "-m", "endostereo", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for command in ("reconstruct", "rectify", "calibrate", "review", "synth", "train", "evaluate", "bench"):
        assert command in out.stdout
