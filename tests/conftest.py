"""Shared test scaffolding: where the read-only test data lives, and skips when it is absent."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO / ".." / "shared" / "data").resolve()


def shared_path(*parts: str) -> Path:
    """Path under ``../shared/data``; skips the calling test when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"test data {path} is absent (tests read it from ../shared/data beside the repository)")
    return path


@pytest.fixture
def shared_data() -> Path:
    """The ``../shared/data`` folder (skip when absent)."""
    return shared_path()
