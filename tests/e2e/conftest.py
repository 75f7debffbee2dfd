"""Scaffolding for end-to-end tests: tiny videos, calibration files and a CLI runner."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml


def run_cli(*args: str, timeout: float = 600, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m pipeline ARGS`` and capture its output."""
    return subprocess.run([sys.executable, "-m", "pipeline", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    """Assert the process failed with exit 2 and one error line without a traceback; return it."""
    assert proc.returncode == 2, f"exit {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("endorecon: error:")]
    assert len(errors) == 1, proc.stderr
    assert lines[-1] == errors[0], f"the error runs on over several lines:\n{proc.stderr}"
    return errors[0]


def write_video(path: Path, frames: list[np.ndarray], fps: float = 15.0) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f if f.ndim == 3 else cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def write_calib(path: Path, width: int = 320, height: int = 256, **extra) -> Path:
    data = {"model": "PINHOLE", "width": width, "height": height, "fx": 250.0, "fy": 250.0,
            "cx": width / 2 - 0.5, "cy": height / 2 - 0.5, "dist": []}
    data.update(extra)
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture
def calib(tmp_path) -> Path:
    return write_calib(tmp_path / "calib.yaml")


@pytest.fixture(scope="session")
def small_phantom(tmp_path_factory) -> Path:
    """A small procedural phantom (video, CT volume and mesh, ground truth), made once per session."""
    from pipeline.config import load_config
    from pipeline.demo import DEMO_PRESET
    from pipeline import phantom

    out = tmp_path_factory.mktemp("phantom")
    cfg = load_config(base=DEMO_PRESET)
    phantom.run(cfg.phantom, out_dir=out)
    return out
