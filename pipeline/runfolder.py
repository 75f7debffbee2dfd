"""The run folder: ``runs/<name>/`` with one sub-folder per stage, ``config.yaml`` and ``run.json``.

``run.json`` records, per stage, its status (``running``, ``done``, ``failed``), a fingerprint of
what it depends on (its config section, the hashes of its external inputs and the fingerprints
of the stages it reads from), timings and a summary; plus package versions and input hashes.
A stage whose fingerprint is unchanged and whose folder is complete is skipped on rerun.

Stages run into a temporary folder that replaces the stage folder only when the stage
finished, so an interrupted stage (Ctrl-C, kill -9, disk full) never leaves half a result and
never destroys the previous one.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import platform
import shutil
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from pipeline.errors import InputError, UserError
from pipeline.io_utils import atomic_dir, file_sha256, read_json, write_json, write_text
from pipeline.log import get_logger

log = get_logger(__name__)

_VERSION_PACKAGES = (
    "endorecon", "numpy", "scipy", "torch", "kornia", "pycolmap", "open3d-cpu", "open3d",
    "opencv-contrib-python-headless", "pymeshlab", "SimpleITK", "trimesh",
)


def package_versions() -> dict[str, str]:
    """Versions of Python and the packages that shape results."""
    out = {"python": platform.python_version()}
    for name in _VERSION_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def fingerprint(config_section: Any, inputs: dict[str, str], upstream: dict[str, str]) -> str:
    """Hash of a stage's config section, its external inputs' hashes and upstream fingerprints."""
    payload = json.dumps(
        {"config": config_section, "inputs": inputs, "upstream": upstream}, sort_keys=True, default=str
    )
    return hashlib.sha256(payload.encode()).hexdigest()


@dataclass
class StageRecord:
    """What ``run.json`` says about one stage."""

    status: str
    fingerprint: str
    seconds: float | None = None
    summary: dict | None = None


class RunFolder:
    """A run's folder and its ``run.json`` bookkeeping.

    Example:
        >>> rf = RunFolder(Path("runs/demo"))
        >>> if not rf.is_done("sfm", fp):
        ...     with rf.stage("sfm", fp) as tmp_dir:
        ...         sfm.run(cfg.sfm, frames_dir=rf.stage_dir("frames"), out_dir=tmp_dir)
    """

    def __init__(self, root: str | os.PathLike, name: str | None = None):
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except (PermissionError, FileExistsError, NotADirectoryError) as exc:
            raise UserError(f"cannot create run folder {self.root}: {exc.strerror or exc}; choose a writable --out") from exc
        if not os.access(self.root, os.W_OK):
            raise UserError(f"run folder {self.root} is not writable; choose another --out")
        self.run_json = self.root / "run.json"
        self.state = self._load()
        self.state.setdefault("name", name or self.root.name)
        self.state.setdefault("created", _now())
        self.state.setdefault("stages", {})
        self.state.setdefault("inputs", {})

    # ---------------------------------------------------------------- state

    def _load(self) -> dict:
        if not self.run_json.exists():
            return {}
        try:
            data = read_json(self.run_json)
        except InputError:
            log.warning("%s is unreadable; starting its bookkeeping afresh (stage folders are rerun)", self.run_json)
            return {}
        return data if isinstance(data, dict) else {}

    def save(self) -> None:
        self.state["updated"] = _now()
        self.state["versions"] = package_versions()
        write_json(self.run_json, self.state)

    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def record(self, stage: str) -> StageRecord | None:
        rec = self.state["stages"].get(stage)
        if not rec:
            return None
        return StageRecord(rec.get("status", ""), rec.get("fingerprint", ""), rec.get("seconds"), rec.get("summary"))

    def save_config(self, text: str) -> Path:
        return write_text(self.root / "config.yaml", text)

    def hash_input(self, key: str, path: str | os.PathLike) -> str:
        """SHA-256 of an external input, cached in run.json by (path, size, mtime)."""
        path = Path(path).resolve()
        stat_key = self._stat_key(path)
        cached = self.state["inputs"].get(key)
        if cached and cached.get("path") == str(path) and cached.get("stat") == stat_key:
            return cached["sha256"]
        digest = file_sha256(path)
        self.state["inputs"][key] = {"path": str(path), "stat": stat_key, "sha256": digest}
        return digest

    @staticmethod
    def _stat_key(path: Path) -> list:
        if path.is_dir():
            files = sorted(p for p in path.rglob("*") if p.is_file())
            return [len(files), sum(p.stat().st_size for p in files), max((p.stat().st_mtime_ns for p in files), default=0)]
        st = path.stat()
        return [st.st_size, st.st_mtime_ns]

    # ---------------------------------------------------------------- skip / run

    def is_done(self, stage: str, fp: str, required: Iterable[str] = ()) -> bool:
        """True when ``stage`` finished with fingerprint ``fp`` and its required files exist."""
        rec = self.record(stage)
        if rec is None or rec.status != "done" or rec.fingerprint != fp:
            return False
        folder = self.stage_dir(stage)
        return folder.is_dir() and all((folder / name).exists() for name in required)

    def stage(self, stage: str, fp: str) -> "_StageContext":
        """Context manager: yields a temporary folder; on success it becomes the stage folder."""
        return _StageContext(self, stage, fp)

    def invalidate(self, stages: Iterable[str]) -> None:
        for s in stages:
            if s in self.state["stages"]:
                self.state["stages"][s]["status"] = "stale"
        self.save()


class _StageContext:
    def __init__(self, rf: RunFolder, stage: str, fp: str):
        self.rf, self.stage, self.fp = rf, stage, fp
        self._dir_cm = None
        self.summary: dict = {}
        self._t0 = 0.0

    def __enter__(self) -> "_StageContext":
        self._t0 = time.perf_counter()
        self.rf.state["stages"][self.stage] = {"status": "running", "fingerprint": self.fp, "started": _now()}
        self.rf.save()
        self._dir_cm = atomic_dir(self.rf.stage_dir(self.stage))
        self.tmp_dir = self._dir_cm.__enter__()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        seconds = time.perf_counter() - self._t0
        rec = self.rf.state["stages"][self.stage]
        try:
            self._dir_cm.__exit__(exc_type, exc, tb)
        except BaseException as swap_exc:  # the swap itself failed: record and re-raise
            rec.update(status="failed", error=str(swap_exc), seconds=seconds)
            self.rf.save()
            raise
        if exc_type is None:
            rec.update(status="done", finished=_now(), seconds=round(seconds, 3), summary=self.summary)
        else:
            rec.update(status="interrupted" if exc_type is KeyboardInterrupt else "failed",
                       error=str(exc) or exc_type.__name__, seconds=round(seconds, 3))
        self.rf.save()
        return False


def clean_stale_temporaries(root: Path) -> None:
    """Remove temporary stage folders left by a process that was killed (kill -9)."""
    for p in root.glob(".*.tmp"):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
    for p in root.glob(".*.old"):
        if not p.is_dir():
            continue
        original = p.with_name(p.name[1:-len(".old")])
        if original.exists():
            shutil.rmtree(p, ignore_errors=True)
        else:  # killed between the two renames of a swap: put the previous result back
            os.replace(p, original)
