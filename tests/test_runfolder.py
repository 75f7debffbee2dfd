"""Run folder: atomic writes, a crash mid-write, skip and --force logic, run.json bookkeeping."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from pipeline.errors import UserError
from pipeline.io_utils import atomic_dir, atomic_path, write_json, write_text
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


def test_clean_stale_restores_interrupted_swap(tmp_path):
    (tmp_path / ".sfm.old").mkdir()
    (tmp_path / ".sfm.old" / "cameras.json").write_text("{}")
    (tmp_path / ".dense.abc.tmp").mkdir()
    clean_stale_temporaries(tmp_path)
    assert (tmp_path / "sfm" / "cameras.json").exists()
    assert not (tmp_path / ".dense.abc.tmp").exists()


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
