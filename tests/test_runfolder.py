"""Run folder: atomic writes, a crash mid-write, skip and --force logic, run.json bookkeeping."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from pipeline.errors import UserError
from pipeline.io_utils import atomic_dir, atomic_path, write_json, write_text
from pipeline import runfolder
from pipeline.runfolder import RunFolder, clean_stale_temporaries, fingerprint


def test_atomic_write_replaces_and_leaves_no_temporaries(tmp_path):
    target = tmp_path / "a.txt"
    write_text(target, "one")
    write_text(target, "two")
    assert target.read_text(encoding="utf-8") == "two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


def test_exception_mid_write_keeps_previous_file(tmp_path):
    target = tmp_path / "cloud.ply"
    write_text(target, "previous")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            assert tmp.suffix == ".ply" and tmp.parent == tmp_path
            tmp.write_text("half of a new fi")
            raise RuntimeError("crash")
    assert target.read_text(encoding="utf-8") == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.ply"]


def test_killed_process_mid_write_keeps_previous_file(tmp_path):
    """A real kill -9 during a write: the target keeps its previous content."""
    target = tmp_path / "data.json"
    write_json(target, {"v": 1})
    script = textwrap.dedent(
        f"""
        import os, signal
        from pipeline.io_utils import atomic_path
        with atomic_path({str(target)!r}) as tmp:
            with open(tmp, "w") as fh:
                fh.write('{{"v": 2, "partial')
                fh.flush()
                os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script])
    assert proc.returncode == -9
    assert json.loads(target.read_text(encoding="utf-8")) == {"v": 1}


def test_atomic_dir_swaps_only_on_success(tmp_path):
    d = tmp_path / "stage"
    with atomic_dir(d) as tmp:
        (tmp / "x").write_text("1")
    with pytest.raises(ValueError):
        with atomic_dir(d) as tmp:
            (tmp / "x").write_text("2")
            raise ValueError
    assert (d / "x").read_text(encoding="utf-8") == "1"
    assert [p.name for p in tmp_path.iterdir()] == ["stage"]


def _dead_pid() -> int:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(proc.stdout)


def test_clean_stale_restores_interrupted_swap(tmp_path):
    (tmp_path / ".sfm.old").mkdir()
    (tmp_path / ".sfm.old" / "cameras.json").write_text("{}")
    dead = tmp_path / f".dense.{socket.gethostname()}~{_dead_pid()}~ab12.tmp"  # a killed run's
    dead.mkdir()
    clean_stale_temporaries(tmp_path)
    assert (tmp_path / "sfm" / "cameras.json").exists()
    assert not dead.exists()


def test_clean_keeps_live_and_recent_temporaries(tmp_path):
    """Only a run's own or provably dead temporaries go (a live run's folder was removed before)."""
    live = tmp_path / f".sfm.{socket.gethostname()}~{os.getppid()}~cd34.tmp"  # a live process's
    other_host = tmp_path / ".dense.otherhost~123~ef56.tmp"  # another host's, fresh
    old_other = tmp_path / ".ct.otherhost~123~aa11.tmp"  # another host's, untouched for long
    legacy = tmp_path / ".frames.k2j3h4.tmp"  # unowned, fresh
    for p in (live, other_host, old_other, legacy):
        p.mkdir()
        (p / "x").write_text("1")
    long_ago = time.time() - 2 * runfolder.STALE_S
    os.utime(old_other / "x", (long_ago, long_ago))
    os.utime(old_other, (long_ago, long_ago))
    clean_stale_temporaries(tmp_path)
    assert live.exists() and other_host.exists() and legacy.exists()
    assert not old_other.exists()


def test_stage_done_skip_and_fingerprint_change(tmp_path):
    rf = RunFolder(tmp_path / "run")
    fp = fingerprint({"a": 1}, {"video": "h1"}, {})
    assert not rf.is_done("frames", fp)
    with rf.stage("frames", fp) as ctx:
        (ctx.tmp_dir / "frames.json").write_text("{}")
        ctx.summary = {"selected": 3}
    assert rf.is_done("frames", fp, ["frames.json"])
    assert not rf.is_done("frames", fp, ["missing.ply"])
    assert not rf.is_done("frames", fingerprint({"a": 2}, {"video": "h1"}, {}))
    assert not rf.is_done("frames", fingerprint({"a": 1}, {"video": "h2"}, {}))
    # state persists on disk
    again = RunFolder(tmp_path / "run")
    assert again.is_done("frames", fp, ["frames.json"])
    state = json.loads((tmp_path / "run" / "run.json").read_text(encoding="utf-8"))
    assert state["stages"]["frames"]["summary"] == {"selected": 3}
    assert "numpy" in state["versions"]


def test_failed_stage_keeps_previous_output(tmp_path):
    rf = RunFolder(tmp_path)
    with rf.stage("sfm", "fp1") as ctx:
        (ctx.tmp_dir / "cameras.json").write_text("old")
    with pytest.raises(RuntimeError):
        with rf.stage("sfm", "fp2") as ctx:
            (ctx.tmp_dir / "cameras.json").write_text("new")
            raise RuntimeError("mapping failed")
    assert (tmp_path / "sfm" / "cameras.json").read_text(encoding="utf-8") == "old"
    assert rf.record("sfm").status == "failed"
    assert not rf.is_done("sfm", "fp1")  # the record now says failed; rerun needed


def test_input_hash_cache(tmp_path):
    f = tmp_path / "video.mp4"
    f.write_bytes(b"abc")
    rf = RunFolder(tmp_path / "run")
    h1 = rf.hash_input("frames.source", f)
    f.write_bytes(b"abcd")
    h2 = rf.hash_input("frames.source", f)
    assert h1 != h2


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_run_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    with pytest.raises(UserError, match="writable"):
        RunFolder(ro / "run")


def test_run_folder_under_a_file_is_a_user_error(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(UserError, match="--out"):
        RunFolder(f / "run")


# --------------------------------------------------------------------------- the run-folder lock

_HOLDER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from pipeline.runfolder import RunLock
    lock = RunLock(Path(sys.argv[1]), heartbeat_s=0.2).acquire(wait=False)
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
    lock.release()
    """
)


def _hold(root, seconds: float) -> subprocess.Popen:
    """Another process holding ``root``'s lock for ``seconds``; returns once it holds it."""
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(root), str(seconds)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_lock_refuses_naming_the_holder_then_frees(tmp_path):
    holder = _hold(tmp_path, 60)
    try:
        with pytest.raises(runfolder.RunFolderBusy) as err:
            runfolder.RunLock(tmp_path).acquire(wait=False)
        msg = str(err.value)
        assert f"PID {holder.pid}" in msg and socket.gethostname() in msg and "--wait" in msg and "\n" not in msg
    finally:
        holder.kill()
        holder.wait()
    # killed (kill -9) on this host: provably dead, taken over at once
    t0 = time.monotonic()
    lock = runfolder.RunLock(tmp_path).acquire(wait=False)
    assert time.monotonic() - t0 < 1.0
    info = json.loads((tmp_path / "run.lock").read_text(encoding="utf-8"))
    assert info["pid"] == os.getpid() and info["host"] == socket.gethostname()
    lock.release()
    assert not (tmp_path / "run.lock").exists()


def test_lock_waits_for_the_holder(tmp_path):
    holder = _hold(tmp_path, 1.5)
    t0 = time.monotonic()
    with runfolder.lock_run_folder(tmp_path, wait=30):
        waited = time.monotonic() - t0
    holder.wait()
    assert holder.returncode == 0 and 0.5 < waited < 20
    holder = _hold(tmp_path, 30)
    try:
        with pytest.raises(runfolder.RunFolderBusy, match="after waiting 1 s"):
            runfolder.RunLock(tmp_path).acquire(wait=1.0)
    finally:
        holder.kill()
        holder.wait()


def test_stale_heartbeat_of_another_host_is_taken_over(tmp_path):
    info = {"host": "node17.cluster", "pid": 4242, "token": "node17.cluster~4242~aaaa", "started": "x",
            "heartbeat": time.time(), "command": "endorecon run"}
    (tmp_path / "run.lock").write_text(json.dumps(info))
    with pytest.raises(runfolder.RunFolderBusy, match="node17.cluster, PID 4242"):
        runfolder.RunLock(tmp_path).acquire(wait=False)  # fresh heartbeat: its PID cannot be checked
    info["heartbeat"] = time.time() - 2 * runfolder.STALE_S
    (tmp_path / "run.lock").write_text(json.dumps(info))
    lock = runfolder.RunLock(tmp_path).acquire(wait=False)
    assert json.loads((tmp_path / "run.lock").read_text())["token"] == lock.token
    lock.release()


def test_heartbeat_refreshes_and_a_lost_lock_keeps_no_result(tmp_path):
    rf = RunFolder(tmp_path)
    lock = runfolder.RunLock(tmp_path, heartbeat_s=0.1).acquire(wait=False)
    first = json.loads((tmp_path / "run.lock").read_text())["heartbeat"]
    time.sleep(0.5)
    assert json.loads((tmp_path / "run.lock").read_text())["heartbeat"] > first
    # another run took the folder over (e.g. this one was paused past the stale age)
    other = {"host": "h2", "pid": 1, "token": "h2~1~bbbb", "started": "x", "heartbeat": time.time()}
    (tmp_path / "run.lock").write_text(json.dumps(other))
    with pytest.raises(UserError, match="taken over by"):
        lock.check()
    lock.release()
    assert json.loads((tmp_path / "run.lock").read_text())["token"] == "h2~1~bbbb"  # not ours to remove
    with pytest.raises(runfolder.RunFolderBusy):
        with rf.stage("sfm", "fp"):
            pass


def test_lock_is_reentrant_in_a_thread_exclusive_across_threads(tmp_path):
    import threading

    seen = []
    with runfolder.lock_run_folder(tmp_path, wait=False):
        with runfolder.lock_run_folder(tmp_path, wait=False):  # the same run, nested: fine
            pass
        assert (tmp_path / "run.lock").exists()

        def other():
            try:
                runfolder.RunLock(tmp_path).acquire(wait=False)
            except runfolder.RunFolderBusy:
                seen.append("busy")

        t = threading.Thread(target=other)
        t.start()
        t.join()
    assert seen == ["busy"] and not (tmp_path / "run.lock").exists()


# --------------------------------------------------------------------------- a failed stage's files


def test_failed_stage_keeps_diagnostics_where_the_message_points(tmp_path):
    from pipeline.errors import StageFailed

    rf = RunFolder(tmp_path)
    with pytest.raises(StageFailed) as err:
        with rf.stage("sfm", "fp1") as ctx:
            write_json(ctx.tmp_dir / "sfm.json", {"registered": 3})
            raise StageFailed("sfm", f"registered 3 of 40 keyframes. Details in {ctx.tmp_dir / 'sfm.json'}")
    kept = tmp_path / "sfm.failed"
    assert str(kept / "sfm.json") in str(err.value) and ".tmp" not in str(err.value)
    assert json.loads((kept / "sfm.json").read_text())["registered"] == 3
    assert "registered 3 of 40" in (kept / "error.txt").read_text()
    assert rf.record("sfm").status == "failed" and rf.state["stages"]["sfm"]["diagnostics"] == str(kept)
    assert not list(tmp_path.glob(".*.tmp")) and not (tmp_path / "run.lock").exists()
    with rf.stage("sfm", "fp2") as ctx:  # the next success removes the old diagnostics
        (ctx.tmp_dir / "sfm.json").write_text("{}")
    assert not kept.exists() and (tmp_path / "sfm" / "sfm.json").exists()


def test_two_concurrent_runs_one_refuses_the_other_completes(tmp_path):
    """Two ``reconstruct`` commands on one --out: the second refuses (exit 2, one line naming the
    first); a third with --wait waits and then finds everything done; nothing is corrupted."""
    from tests.conftest import make_small_phantom

    ph = make_small_phantom(tmp_path / "ph", seed=2, frames=12, path_length_mm=6.0, size=(160, 128), video=True)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "pipeline", "reconstruct", str(ph / "video.mp4"), "--intrinsics",
           str(ph / "intrinsics.yaml"), "--mask", str(ph / "mask.png"), "--out", str(out), "--fast",
           "--set", "dense.poisson_depth=5"]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(out.glob(".*.tmp")) and time.monotonic() < deadline:  # the first is inside a stage
        time.sleep(0.05)
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    waiting = subprocess.Popen([*cmd, "--wait"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out1, err1 = first.communicate(timeout=300)
    out3, err3 = waiting.communicate(timeout=300)
    assert first.returncode == 0, err1[-2000:]
    assert second.returncode == 2, second.stderr[-2000:]
    lines = [ln for ln in second.stderr.splitlines() if ln.startswith("endorecon: error:")]
    assert len(lines) == 1 and f"PID {first.pid}" in lines[0] and "in use" in lines[0] and "Traceback" not in second.stderr
    assert waiting.returncode == 0, err3[-2000:]
    state = json.loads((out / "run.json").read_text(encoding="utf-8"))
    assert all(state["stages"][s]["status"] == "done" for s in ("frames", "sfm", "dense"))
    assert "up to date" in out3 + err3  # the waiting run found the first run's results complete
    assert (out / "dense" / "cloud.ply").stat().st_size > 0
    assert not list(out.glob(".*.tmp")) and not list(out.glob(".*.old")) and not (out / "run.lock").exists()


def test_unreadable_lock_file_refuses_with_what_to_do(tmp_path):
    (tmp_path / "run.lock").write_text("not a lock")
    t0 = time.monotonic()
    with pytest.raises(runfolder.RunFolderBusy, match="unreadable run.lock; if no run uses the folder, delete"):
        runfolder.RunLock(tmp_path).acquire(wait=False)
    assert time.monotonic() - t0 < 2.0
