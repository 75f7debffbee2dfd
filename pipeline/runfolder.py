"""The run folder: ``runs/<name>/`` with one sub-folder per stage, ``config.yaml`` and ``run.json``.

``run.json`` records, per stage, its status (``running``, ``done``, ``failed``), a fingerprint of
what it depends on (its config section, the hashes of its external inputs and the fingerprints
of the stages it reads from), timings and a summary; plus package versions and input hashes.
A stage whose fingerprint is unchanged and whose folder is complete is skipped on rerun.

Stages run into a temporary folder that replaces the stage folder only when the stage
finished, so an interrupted stage (Ctrl-C, kill -9, disk full) never leaves half a result and
never destroys the previous one. A stage that fails keeps what it wrote in ``<stage>.failed/``
(the error message names files there), until the stage next succeeds.

One run at a time uses a run folder: :class:`RunLock` holds ``run.lock`` (created atomically,
naming host, PID and a token, with a heartbeat that the holder refreshes). A second run refuses
with one line naming the holder, or waits; a lock whose holder is provably dead (same host, no
such process) or whose heartbeat is stale (another host's PID cannot be checked) is taken over.
Temporary folders carry their owner's token, so a run removes only its own temporaries and those
of provably dead owners.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import platform
import secrets
import shutil
import socket
import threading
import time
import traceback
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from pipeline.errors import InputError, UserError
from pipeline.io_utils import file_sha256, read_json, write_json, write_text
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
        held = held_lock(self.root)
        if held is not None:  # never overwrite the bookkeeping of a run that took the folder over
            held.check()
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

    @contextlib.contextmanager
    def locked(self, wait: bool | float | None = None) -> Iterator["RunLock"]:
        """Hold this folder's :class:`RunLock` (re-entrant in one thread); re-reads ``run.json`` once held.

        ``wait``: False refuses at once when another run holds the folder (:class:`RunFolderBusy`),
        True waits for it, a number waits at most that many seconds; None uses the process default
        (:func:`set_default_wait`, the CLI's ``--wait``).
        """
        fresh = held_lock(self.root) is None
        with lock_run_folder(self.root, wait=wait) as lock:
            if fresh:  # another run may have changed the bookkeeping while we waited
                self.reload()
            yield lock

    def reload(self) -> None:
        """Re-read ``run.json`` (keeps this object's cached input hashes)."""
        inputs = self.state.get("inputs", {})
        self.state = self._load()
        self.state.setdefault("name", self.root.name)
        self.state.setdefault("created", _now())
        self.state.setdefault("stages", {})
        self.state.setdefault("inputs", {})
        for k, v in inputs.items():
            self.state["inputs"].setdefault(k, v)

    def invalidate(self, stages: Iterable[str]) -> None:
        for s in stages:
            if s in self.state["stages"]:
                self.state["stages"][s]["status"] = "stale"
        self.save()


# --------------------------------------------------------------------------- the run-folder lock

LOCK_NAME = "run.lock"
#: seconds between two refreshes of the holder's heartbeat
HEARTBEAT_S = 10.0
#: a heartbeat older than this means the holder is gone (a PID on another host cannot be
#: checked); generous because a long native call may hold the GIL between two heartbeats
STALE_S = 120.0
#: seconds between two looks at a busy lock while waiting
POLL_S = 0.5

_HOST = socket.gethostname()
_defaults = {"wait": False}


def set_default_wait(wait: bool | float) -> None:
    """Process-wide default of ``wait`` for run-folder locks (the CLI's ``--wait``)."""
    _defaults["wait"] = wait


class RunFolderBusy(UserError):
    """Another run holds the run folder's lock."""


def _pid_start(pid: int) -> str | None:
    """Start time of a process (Linux clock ticks since boot), so that a reused PID is not mistaken."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rfind(")") + 2:].split()
    return fields[19] if len(fields) > 19 else None


def _pid_alive(pid: int, start: str | None) -> bool:
    """True unless the process ``pid`` (started at ``start``) provably no longer runs on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        pass
    if start is not None:
        now_start = _pid_start(pid)
        if now_start is not None and now_start != start:  # the PID was reused by a newer process
            return False
    return True


def _parse_token(token: str) -> tuple[str, int, str] | None:
    """``host~pid~random`` -> (host, pid, random); None for a name without an owner."""
    parts = token.rsplit("~", 2)
    if len(parts) != 3 or not parts[1].isdigit():
        return None
    return parts[0], int(parts[1]), parts[2]


@dataclass
class LockInfo:
    """Content of ``run.lock``."""

    host: str
    pid: int
    token: str
    started: str
    heartbeat: float
    """time.time() of the holder's last refresh (holder's clock)."""
    command: str = ""
    pid_start: str | None = None

    def describe(self) -> str:
        age = max(0.0, time.time() - self.heartbeat)
        what = f"'{self.command}' " if self.command else ""
        return f"{what}(host {self.host}, PID {self.pid}, since {self.started}, heartbeat {age:.0f} s ago)"

    def dead(self, stale_s: float) -> str | None:
        """Why the holder is provably gone, or None while it may still run."""
        if self.host == _HOST and not _pid_alive(self.pid, self.pid_start):
            return f"process {self.pid} on this host no longer runs"
        if time.time() - self.heartbeat > stale_s:
            return f"heartbeat {time.time() - self.heartbeat:.0f} s old (> {stale_s:.0f} s)"
        return None


def _read_lock(path: Path) -> LockInfo | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return LockInfo(**{k: data[k] for k in ("host", "pid", "token", "started", "heartbeat")},
                        command=data.get("command", ""), pid_start=data.get("pid_start"))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _command_line() -> str:
    import sys

    argv = [Path(sys.argv[0]).name if sys.argv else "python", *sys.argv[1:]]
    text = " ".join(argv)
    return text if len(text) <= 120 else text[:117] + "..."


class RunLock:
    """``run.lock`` in a run folder: taken atomically, refreshed by a heartbeat thread.

    The lock file is written completely under a private name and then hard-linked to
    ``run.lock`` (``link`` fails when the name exists, atomically, on local and network file
    systems), so a reader never sees half a lock. Taking over a dead holder's lock goes through
    ``run.lock.break`` (one breaker at a time), which re-reads the lock before removing it.

    Example:
        >>> with RunLock(Path("runs/case1")).acquire(wait=False):
        ...     ...  # run stages
    """

    def __init__(self, root: Path, *, heartbeat_s: float = HEARTBEAT_S, stale_s: float = STALE_S):
        self.root = Path(root)
        self.path = self.root / LOCK_NAME
        self.heartbeat_s, self.stale_s = heartbeat_s, stale_s
        self.token = f"{_HOST}~{os.getpid()}~{secrets.token_hex(4)}"
        self.lost: LockInfo | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._info: LockInfo | None = None

    # ------------------------------------------------------------ acquire / release

    def _write_new(self) -> bool:
        self._info = LockInfo(_HOST, os.getpid(), self.token, _now(), time.time(), _command_line(), _pid_start(os.getpid()))
        private = self.root / f".{LOCK_NAME}.{self.token}"
        private.write_text(json.dumps(self._info.__dict__), encoding="utf-8")
        try:
            os.link(private, self.path)
            return True
        except FileExistsError:
            return False
        finally:
            private.unlink(missing_ok=True)

    def _break(self, judged: LockInfo, why: str) -> None:
        """Remove the lock of a dead holder (the one judged, not a newer one)."""
        breaker = self.root / f"{LOCK_NAME}.break"
        try:
            fd = os.open(breaker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:  # a breaker that died mid-break leaves its file; breaking takes milliseconds
                if time.time() - breaker.stat().st_mtime > 30:
                    breaker.unlink(missing_ok=True)
            except OSError:
                pass
            return
        try:
            os.close(fd)
            now = _read_lock(self.path)
            if now is not None and now.token == judged.token:
                log.warning("run folder %s: taking over the lock of %s: %s", self.root, judged.describe(), why)
                self.path.unlink(missing_ok=True)
        finally:
            breaker.unlink(missing_ok=True)

    def acquire(self, wait: bool | float | None = None) -> "RunLock":
        """Take the lock; raise :class:`RunFolderBusy` (or wait, see ``wait``) while another run holds it."""
        wait = _defaults["wait"] if wait is None else wait
        deadline = None if wait is True else time.monotonic() + (0.0 if wait is False else float(wait))
        announced = False
        while True:
            if self._write_new():
                break
            holder = _read_lock(self.path)
            if holder is None:  # released between our link and read, or unreadable (not written by endorecon)
                try:
                    age = time.time() - self.path.stat().st_mtime
                except FileNotFoundError:
                    continue
                if age > self.stale_s:
                    self.path.unlink(missing_ok=True)
                    continue
                if deadline is not None and time.monotonic() >= deadline:
                    raise RunFolderBusy(f"run folder {self.root} has an unreadable {LOCK_NAME}; if no run uses the "
                                        f"folder, delete {self.path} and rerun")
                time.sleep(POLL_S)
                continue
            why = holder.dead(self.stale_s)
            if why is not None:
                self._break(holder, why)
                continue
            if deadline is not None and time.monotonic() >= deadline:
                waited = "" if wait is False else f" after waiting {float(wait):.0f} s"
                raise RunFolderBusy(f"run folder {self.root} is in use by {holder.describe()}{waited}; "
                                    "wait for it to finish, rerun with --wait, or choose another --out")
            if not announced:
                log.info("run folder %s is in use by %s; waiting", self.root, holder.describe())
                announced = True
            time.sleep(POLL_S)
        self._thread = threading.Thread(target=self._beat, name=f"run.lock heartbeat {self.root}", daemon=True)
        self._thread.start()
        return self

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            current = _read_lock(self.path)
            if current is None or current.token != self.token:
                self.lost = current or LockInfo("?", 0, "", "?", 0.0)
                log.error("run folder %s: lost the lock to %s", self.root,
                          current.describe() if current else "another run (lock removed)")
                return
            self._info.heartbeat = time.time()
            private = self.root / f".{LOCK_NAME}.{self.token}"
            try:
                private.write_text(json.dumps(self._info.__dict__), encoding="utf-8")
                os.replace(private, self.path)
            except OSError as exc:  # a full disk must not kill the run; the next beat retries
                log.warning("run folder %s: could not refresh the lock heartbeat: %s", self.root, exc)
                private.unlink(missing_ok=True)

    def check(self) -> None:
        """Raise :class:`UserError` when another run took this lock over (our results must not land)."""
        current = _read_lock(self.path)
        if self.lost is not None or current is None or current.token != self.token:
            holder = current.describe() if current else "another run"
            raise UserError(f"run folder {self.root} was taken over by {holder} while this run used it "
                            f"(this run's heartbeat went stale); its result was not kept; rerun with --wait")

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        current = _read_lock(self.path)
        if current is not None and current.token == self.token:
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


_held: dict[tuple[str, int], list] = {}  # (root, thread id) -> [RunLock, depth]
_held_guard = threading.Lock()


def _key(root: Path) -> tuple[str, int]:
    return (str(Path(root).resolve()), threading.get_ident())


def held_lock(root: Path) -> RunLock | None:
    """The lock that this thread holds on ``root``, if any."""
    with _held_guard:
        entry = _held.get(_key(root))
    return entry[0] if entry else None


@contextlib.contextmanager
def lock_run_folder(root: Path, wait: bool | float | None = None) -> Iterator[RunLock]:
    """Hold ``root``'s :class:`RunLock` (re-entrant in one thread; other threads and processes wait or refuse)."""
    key = _key(root)
    with _held_guard:
        entry = _held.get(key)
        if entry is not None:
            entry[1] += 1
    if entry is None:
        lock = RunLock(Path(root)).acquire(wait)
        entry = [lock, 1]
        with _held_guard:
            _held[key] = entry
    try:
        yield entry[0]
    finally:
        with _held_guard:
            entry[1] -= 1
            last = entry[1] == 0
            if last:
                _held.pop(key, None)
        if last:
            entry[0].release()


# --------------------------------------------------------------------------- one stage


def failed_dir(root: Path, stage: str) -> Path:
    """Where a failed stage's files are kept: ``<root>/<stage>.failed``."""
    return Path(root) / f"{stage}.failed"


class _StageContext:
    def __init__(self, rf: RunFolder, stage: str, fp: str):
        self.rf, self.stage, self.fp = rf, stage, fp
        self._lock_cm: contextlib.AbstractContextManager | None = None
        self.summary: dict = {}
        self._t0 = 0.0

    def __enter__(self) -> "_StageContext":
        # a stage run outside run_pipeline (e.g. the demo's phantom) still holds the folder
        self._lock_cm = self.rf.locked()
        lock = self._lock_cm.__enter__()
        try:
            self._t0 = time.perf_counter()
            self.rf.state["stages"][self.stage] = {"status": "running", "fingerprint": self.fp, "started": _now()}
            self.rf.save()
            self.tmp_dir = self.rf.root / f".{self.stage}.{lock.token}.tmp"
            if self.tmp_dir.exists():  # our own, from an earlier try of this stage in this run
                shutil.rmtree(self.tmp_dir)
            self.tmp_dir.mkdir()
        except BaseException:
            self._lock_cm.__exit__(None, None, None)
            raise
        return self

    def _swap(self) -> None:
        held_lock(self.rf.root).check()  # a run that lost the folder must not replace a result
        final = self.rf.stage_dir(self.stage)
        old = None
        if final.exists():
            old = final.with_name(f".{final.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
        os.replace(self.tmp_dir, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        shutil.rmtree(failed_dir(self.rf.root, self.stage), ignore_errors=True)  # diagnostics of an earlier failure

    def _keep_failed(self, exc: BaseException) -> Path | None:
        """Move the temporary folder to ``<stage>.failed`` and point the error's message there."""
        kept = failed_dir(self.rf.root, self.stage)
        try:
            shutil.rmtree(kept, ignore_errors=True)
            os.replace(self.tmp_dir, kept)
            text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
            (kept / "error.txt").write_text(text.replace(str(self.tmp_dir), str(kept)), encoding="utf-8")
        except OSError as move_exc:
            log.warning("could not keep the failed %s stage's files in %s: %s", self.stage, kept, move_exc)
            shutil.rmtree(self.tmp_dir, ignore_errors=True)
            return None
        old, new = str(self.tmp_dir), str(kept)
        if exc.args and any(isinstance(a, str) and old in a for a in exc.args):
            exc.args = tuple(a.replace(old, new) if isinstance(a, str) else a for a in exc.args)
        return kept

    def __exit__(self, exc_type, exc, tb) -> bool:
        seconds = time.perf_counter() - self._t0
        rec = self.rf.state["stages"][self.stage]
        try:
            if exc_type is None:
                try:
                    self._swap()
                except BaseException as swap_exc:  # the swap itself failed: record and re-raise
                    shutil.rmtree(self.tmp_dir, ignore_errors=True)
                    rec.update(status="failed", error=str(swap_exc), seconds=seconds)
                    with contextlib.suppress(UserError):
                        self.rf.save()
                    raise
                rec.update(status="done", finished=_now(), seconds=round(seconds, 3), summary=self.summary)
            elif exc_type is KeyboardInterrupt:
                shutil.rmtree(self.tmp_dir, ignore_errors=True)
                rec.update(status="interrupted", error="interrupted", seconds=round(seconds, 3))
            else:
                kept = self._keep_failed(exc)
                rec.update(status="failed", error=str(exc) or exc_type.__name__, seconds=round(seconds, 3))
                if kept is not None:
                    rec["diagnostics"] = str(kept)
            if exc_type is None:
                self.rf.save()
            else:
                with contextlib.suppress(UserError):  # keep the stage's own error, not a lock complaint
                    self.rf.save()
        finally:
            self._lock_cm.__exit__(None, None, None)
        return False


# --------------------------------------------------------------------------- clean-up


def _temp_owner_gone(path: Path, own_token: str | None, stale_s: float) -> bool:
    """True when the temporary folder ``.<stage>.<token>.tmp`` is this run's own or its owner is gone."""
    token = path.name[1:-len(".tmp")].split(".", 1)[-1]
    if own_token is not None and token == own_token:
        return True
    owner = _parse_token(token)
    if owner is not None and owner[0] == _HOST:
        return not _pid_alive(owner[1], None)
    # another host's (its PID cannot be checked) or an unowned name: only when long untouched
    try:
        newest = max([path.stat().st_mtime, *(p.stat().st_mtime for p in path.iterdir())])
    except OSError:
        return False
    return time.time() - newest > stale_s


def clean_stale_temporaries(root: Path, stale_s: float = STALE_S) -> None:
    """Remove temporary stage folders of this run or of provably dead runs (kill -9); restore half swaps.

    A live run's temporary folder is never removed: folders are named after their owner's lock
    token (host, PID), and another host's folder only goes once untouched for ``stale_s``.
    """
    root = Path(root)
    with lock_run_folder(root) as lock:  # restoring a swap is only safe while no other run can be mid-swap
        for p in root.glob(".*.tmp"):
            if p.is_dir() and _temp_owner_gone(p, lock.token, stale_s):
                shutil.rmtree(p, ignore_errors=True)
        for p in root.glob(f".{LOCK_NAME}.*"):  # a lock file half taken by a process that then died
            owner = _parse_token(p.name[len(LOCK_NAME) + 2:])
            if owner is not None and owner[0] == _HOST and not _pid_alive(owner[1], None):
                p.unlink(missing_ok=True)
        _restore_swaps(root)


def _restore_swaps(root: Path) -> None:
    for p in root.glob(".*.old"):
        if not p.is_dir():
            continue
        original = p.with_name(p.name[1:-len(".old")])
        if original.exists():
            shutil.rmtree(p, ignore_errors=True)
        else:  # killed between the two renames of a swap: put the previous result back
            os.replace(p, original)
