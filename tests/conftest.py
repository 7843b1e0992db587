"""Shared fixtures. Data in ../shared is there in CI: a test that needs it fails when it is
missing and CI=true, and skips with a clear message otherwise."""
from __future__ import annotations

import os
from pathlib import Path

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


@pytest.fixture
def shared():
    return shared_path
