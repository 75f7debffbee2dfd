"""End to end on a small phantom: the demo command, its accuracy against ground truth, and
resuming after Ctrl-C and kill -9 with the same results."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.e2e.conftest import run_cli

#: the README's demo as it is: a shorter path (fewer frames) sees a view that only slides down the
#: tube, which the registration must flag, so a smaller demo cannot stand in for it
SMALL: list[str] = []


def _state(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "run"
    proc = run_cli("demo", "--out", out, *SMALL, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_demo_outputs_and_accuracy(demo_run):
    state = _state(demo_run)
    for stage in ("phantom", "frames", "sfm", "dense", "ct", "register", "evaluate", "report"):
        assert state["stages"][stage]["status"] == "done", stage
    assert (demo_run / "config.yaml").exists()
    assert (demo_run / "report" / "report.html").stat().st_size > 100_000
    reg = json.loads((demo_run / "register" / "registration.json").read_text(encoding="utf-8"))
    assert reg["success"] is True
    ev = json.loads((demo_run / "evaluate" / "evaluate.json").read_text(encoding="utf-8"))
    # accuracy against the phantom's ground truth (independent of the registration's own residuals)
    assert ev["camera_centre_rms_best_similarity_mm"] < 0.2
    assert ev["camera_centre_rms_mm"] < 0.5
    assert ev["median_abs_distance_to_truth_mm"] < 0.2
    metrics = json.loads((demo_run / "report" / "metrics.json").read_text(encoding="utf-8"))
    assert "ground_truth" in metrics or "extra_ground_truth" in metrics


def test_rerun_skips_everything(demo_run):
    before = _state(demo_run)["stages"]
    proc = run_cli("demo", "--out", demo_run, *SMALL, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    after = _state(demo_run)["stages"]
    for stage, rec in before.items():
        assert after[stage].get("finished") == rec.get("finished"), f"{stage} was rerun"


def test_changed_config_reruns_only_dependants(demo_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(demo_run, run)
    before = _state(run)["stages"]
    proc = run_cli("demo", "--out", run, *SMALL, "--set", "report.max_distance_mm=4.0", timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    after = _state(run)["stages"]
    rerun = {s for s in after if after[s].get("finished") != before[s].get("finished")}
    assert rerun == {"report"}


def _start(out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipeline", "demo", "--out", str(out), *SMALL],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_stage(proc: subprocess.Popen, out: Path, stage: str, timeout: float = 600) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            pytest.fail(f"process ended before stage {stage} started: {proc.stderr.read()[-2000:]}")
        rec = _state(out).get("stages", {}).get(stage)
        if rec and rec.get("status") == "running":
            time.sleep(1.0)  # let it get going
            return
        time.sleep(0.2)
    pytest.fail(f"stage {stage} did not start within {timeout} s")


def test_resume_after_ctrl_c_and_kill_9(demo_run, tmp_path):
    out = tmp_path / "run"
    # 1. Ctrl-C during sfm: exit 130, one line, sfm marked interrupted, earlier stages done
    proc = _start(out)
    _wait_for_stage(proc, out, "sfm")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "resume" in err and "Traceback" not in err
    st = _state(out)["stages"]
    assert st["frames"]["status"] == "done" and st["sfm"]["status"] == "interrupted"
    frames_finished = st["frames"]["finished"]
    # 2. kill -9 during dense: nothing to clean up by hand
    proc = _start(out)
    _wait_for_stage(proc, out, "dense")
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    st = _state(out)["stages"]
    assert st["sfm"]["status"] == "done" and st["dense"]["status"] == "running"
    sfm_finished = st["sfm"]["finished"]
    # 3. the same command again finishes from the last finished stage
    proc = run_cli("demo", "--out", out, *SMALL, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    st = _state(out)["stages"]
    assert st["frames"]["finished"] == frames_finished and st["sfm"]["finished"] == sfm_finished
    assert all(rec["status"] == "done" for rec in st.values())
    assert not list(out.glob(".*.tmp")), "temporary folders left behind"
    # 4. the same results as the uninterrupted run: bit-identical poses (the sfm stage is
    # deterministic), and the same accuracy downstream
    np.testing.assert_array_equal(_centres_sfm(out), _centres_sfm(demo_run))
    a = json.loads((demo_run / "evaluate" / "evaluate.json").read_text(encoding="utf-8"))
    b = json.loads((out / "evaluate" / "evaluate.json").read_text(encoding="utf-8"))
    assert b["frames_compared"] == a["frames_compared"]
    for key in ("camera_centre_rms_mm", "median_abs_distance_to_truth_mm", "camera_centre_rms_best_similarity_mm"):
        assert b[key] == pytest.approx(a[key], rel=0.05, abs=0.01), key
    np.testing.assert_allclose(_centres_ct(out), _centres_ct(demo_run), atol=0.1)


def _centres_sfm(run: Path) -> np.ndarray:
    cams = json.loads((run / "sfm" / "cameras.json").read_text(encoding="utf-8"))["images"]
    return np.array([c["center"] for c in sorted(cams, key=lambda c: c["name"])])


def _centres_ct(run: Path) -> np.ndarray:
    """Registered camera centres mapped into CT mm, in name order."""
    from pipeline.geometry import apply

    T = np.array(json.loads((run / "register" / "registration.json").read_text(encoding="utf-8"))["T_ct_from_cloud"])
    cams = json.loads((run / "sfm" / "cameras.json").read_text(encoding="utf-8"))["images"]
    return apply(T, np.array([c["center"] for c in sorted(cams, key=lambda c: c["name"])]))
