"""Shared fixtures. Data in ../shared is there in CI: a test that needs it fails when it is
missing and CI=true, and skips with a clear message otherwise."""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("ENDOSTEREO_SHARED", REPO.parent / "shared"))


def shared_path(*parts: str) -> Path:
    """Path under ../shared; fails in CI, skips elsewhere, when it does not exist."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        msg = f"shared data {path} is missing"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg + " (CI=true: shared data must be present)")
        pytest.skip(msg + "; set ENDOSTEREO_SHARED or place ../shared beside the repository")
    return path


def benchmark_script(name: str) -> ModuleType:
    """``benchmarks/NAME.py`` imported as a module (once; its folder on the path, for the scripts
    that import the ones beside them; in ``sys.modules``, where dataclasses look their module up)."""
    key = f"benchmark_{name}"
    if key not in sys.modules:
        if str(REPO / "benchmarks") not in sys.path:
            sys.path.insert(0, str(REPO / "benchmarks"))
        spec = importlib.util.spec_from_file_location(key, REPO / "benchmarks" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


@pytest.fixture
def shared():
    return shared_path
