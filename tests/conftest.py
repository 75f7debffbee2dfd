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


def make_small_phantom(out_dir: Path, *, seed: int, frames: int, path_length_mm: float,
                       size: tuple[int, int] | None = None, video: bool = False) -> Path:
    """A small procedural phantom without its CT volume (fast), for stage tests; returns ``out_dir``."""
    from pipeline.phantom import PhantomConfig
    from pipeline.phantom import run as phantom

    cfg = PhantomConfig(seed=seed)
    cfg.write_ct = False
    cfg.write_video = video
    cfg.endoscope.frames = frames
    if size is not None:
        cfg.endoscope.width, cfg.endoscope.height = size
    cfg.path.length_mm = path_length_mm
    phantom(cfg, out_dir=out_dir)
    return out_dir
