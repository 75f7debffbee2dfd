"""Run a cohort on Dask distributed: one task per (case, stage), chained per case.

Each task calls the same :func:`pipeline.orchestrate.run_pipeline` as ``endorecon run`` with
``stages=[stage]`` on ``<out>/<case>/``, so fingerprints decide what reruns (a rerun of an
unchanged cohort does no stage work; a killed batch resumes at the first unfinished stage of each
case). Stages are the unit of work, so case A's ``dense`` runs while case B's ``sfm`` runs.

A stage that fails with a user-level error (:class:`~pipeline.errors.UserError`: bad video,
SfM too weak, ...) is a *result*: the task returns it, the case's later stages are skipped and the
other cases go on; such a failure is not retried, since it would fail again. A crash (an
unexpected exception, or the worker process dying: ``kill -9``, out of memory) is retried by
Dask, up to ``retries`` times. The run-folder lock makes a retry safe: it waits while a first try
that is still alive holds the folder, and takes over the lock and removes the temporaries of a
first try whose process is dead.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from pipeline.batch.manifest import Case, Cohort, case_inputs
from pipeline.errors import UserError
from pipeline.log import get_logger

log = get_logger(__name__)

#: Dask topic of the tasks' progress events
TOPIC = "endorecon-batch"


@dataclass
class BatchOptions:
    """How to run a cohort."""

    scheduler: str | None = None
    """Address of an existing Dask scheduler (``tcp://host:8786``); None = an embedded LocalCluster."""
    workers: int | None = None
    """Worker processes of the embedded LocalCluster (None = CPU cores // ``stage_threads``)."""
    stage_threads: int = 1
    """CPU threads of each stage (sfm, dense, register); each worker runs one stage at a time."""
    retries: int = 1
    """Extra tries of a task that crashed (exception or dead worker); user-level failures are final."""
    lock_wait: bool | float = True
    """Wait for a case folder that another run holds (True), at most N seconds, or refuse (False)."""
    dashboard: bool = True
    """Serve the Dask dashboard of the embedded cluster (on a free port)."""


@dataclass
class TaskResult:
    """What one (case, stage) task did."""

    case: str
    stage: str
    status: str
    """``ran``, ``skipped`` (up to date), ``failed``, ``upstream-failed`` or ``crashed``."""
    stage_s: float = 0.0
    """Seconds inside the stage (0 when skipped)."""
    task_s: float = 0.0
    """Seconds of the whole task on the worker (stage + orchestration)."""
    t_start: float = 0.0
    t_end: float = 0.0
    worker_pid: int = 0
    host: str = ""
    error: str = ""

    @property
    def overhead_s(self) -> float:
        return max(0.0, self.task_s - self.stage_s)


@dataclass
class BatchResult:
    """What a batch did."""

    out_dir: Path
    cases: list[str]
    stages: dict[str, list[str]]
    """Per case, the stages it runs (in order)."""
    tasks: dict[tuple[str, str], TaskResult]
    wall_s: float
    workers: int
    scheduler: str
    dashboard: str | None
    case_status: dict[str, str] = field(default_factory=dict)
    """Per case: ``ok`` or ``failed``."""

    @property
    def failed_cases(self) -> list[str]:
        return [c for c, s in self.case_status.items() if s != "ok"]


def _emit(event: dict) -> None:
    """Send a progress event to the client (no-op outside a Dask worker)."""
    try:
        from distributed import get_worker

        get_worker().log_event(TOPIC, event)
    except (ImportError, ValueError):
        pass


@contextlib.contextmanager
def _case_log(run_dir: Path):
    """Send this thread's pipeline log lines to ``<case>/batch.log`` (the terminal shows the progress table)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    root = logging.getLogger("pipeline")
    handler = logging.FileHandler(run_dir / "batch.log", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    tid = threading.get_ident()
    handler.addFilter(lambda record: record.thread == tid)
    old_level, old_propagate = root.level, root.propagate
    root.addHandler(handler)
    if root.level == logging.NOTSET or root.level > logging.INFO:
        root.setLevel(logging.INFO)
    root.propagate = False
    try:
        yield
    finally:
        root.removeHandler(handler)
        handler.close()
        root.setLevel(old_level)
        root.propagate = old_propagate


def stage_task(case: Case, stage: str, run_dir: str, upstream: dict | None, lock_wait: bool | float = True) -> dict:
    """One Dask task: run ``stage`` of ``case`` into ``run_dir`` (skipped when up to date)."""
    import socket

    t_start = time.time()
    base = dict(case=case.name, stage=stage, t_start=t_start, worker_pid=os.getpid(), host=socket.gethostname())
    if upstream is not None and upstream["status"] in ("failed", "upstream-failed", "crashed"):
        return {**base, "status": "upstream-failed", "error": upstream.get("error", ""), "t_end": time.time()}
    _emit({"case": case.name, "stage": stage, "event": "start", "pid": os.getpid(), "t": t_start})
    from pipeline.orchestrate import run_pipeline

    try:
        with _case_log(Path(run_dir)):
            res = run_pipeline(case.resolved_config(), case_inputs(case), Path(run_dir), stages=[stage], wait=lock_wait)
    except UserError as exc:  # a result (bad input, stage too weak): final, not retried
        t_end = time.time()
        return {**base, "status": "failed", "error": str(exc), "t_end": t_end, "task_s": t_end - t_start}
    t_end = time.time()
    ran = stage in res.ran
    return {**base, "status": "ran" if ran else "skipped", "stage_s": float(res.seconds.get(stage, 0.0)),
            "t_end": t_end, "task_s": t_end - t_start}


def case_stages(case: Case) -> list[str]:
    """The stages that ``case``'s inputs enable, in order."""
    from pipeline.orchestrate import SPECS, STAGES

    inputs = case_inputs(case)
    return [s for s in STAGES if SPECS[s].enabled(inputs)]


@contextlib.contextmanager
def environ_kept():
    """This process's environment as it was, after the block.

    A LocalCluster's nannies apply ``distributed.nanny.pre-spawn-environ`` (by default one
    OpenMP and BLAS thread) to the process they run in, this one, and leave it there: every
    process started from it afterwards would inherit one thread (in the test suite the demo
    after a batch took 144 s instead of 95 s).
    """
    saved = dict(os.environ)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


@contextlib.contextmanager
def open_client(opts: BatchOptions):
    """A Dask client: to ``opts.scheduler``, or to an embedded LocalCluster sized to the machine."""
    import dask
    from distributed import Client, LocalCluster

    if opts.scheduler:
        try:
            client = Client(opts.scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise UserError(f"cannot reach the Dask scheduler at {opts.scheduler} ({exc}); "
                            "check --scheduler (tcp://host:8786) or omit it to run on this machine") from None
        try:
            yield client
        finally:
            client.close()
        return
    threads = max(1, opts.stage_threads)
    n = opts.workers or max(1, (os.cpu_count() or 1) // threads)
    env = {k: str(threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    # COLMAP's glog warnings (one per failed bundle-adjustment step) from every worker would bury the
    # progress table; errors still show, and each case's own log is in <case>/batch.log
    env.setdefault("GLOG_minloglevel", os.environ.get("GLOG_minloglevel", "2"))
    settings = {
        "distributed.nanny.pre-spawn-environ": env,  # numeric libraries in the workers: the stage threads
        # a worker that dies mid-task (kill -9, OOM) makes its task 'suspicious'; allow the retries
        "distributed.scheduler.allowed-failures": max(0, opts.retries),
        "distributed.worker.daemon": False,  # stages may start their own processes
        "distributed.admin.tick.limit": "60s",  # a stage holding the GIL is not a stuck worker
    }
    with dask.config.set(settings), environ_kept():
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=":0" if opts.dashboard else None,
                               silence_logs=logging.ERROR)
        try:
            client = Client(cluster)
            try:
                yield client
            finally:
                client.close()
        finally:
            cluster.close()


class _Tracker:
    """Task states for the progress display, fed by the workers' events and finished futures."""

    def __init__(self, cases: list[str], stages: dict[str, list[str]]):
        self.cases, self.stages = cases, stages
        self.state: dict[tuple[str, str], str] = {(c, s): "pending" for c in cases for s in stages[c]}
        self.started: dict[tuple[str, str], float] = {}
        self.results: dict[tuple[str, str], TaskResult] = {}
        self.guard = threading.Lock()

    def on_event(self, event: Any) -> None:
        msg = event[1] if isinstance(event, tuple) else event
        if isinstance(msg, dict) and msg.get("event") == "start":
            key = (msg["case"], msg["stage"])
            with self.guard:
                if key in self.state and key not in self.results:
                    self.state[key] = "running"
                    self.started[key] = time.time()

    def finish(self, res: TaskResult) -> None:
        with self.guard:
            self.results[(res.case, res.stage)] = res
            self.state[(res.case, res.stage)] = res.status


def _result_from(case: str, stage: str, data: dict) -> TaskResult:
    keys = TaskResult.__dataclass_fields__
    return TaskResult(**{k: v for k, v in data.items() if k in keys})


def _cohort_folder(out_dir: str | os.PathLike) -> Path:
    """The cohort folder, resolved and created (one line naming it when it cannot be)."""
    out = Path(out_dir).resolve()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create the cohort folder {out}: {exc.strerror or exc}; choose a writable --out") from None
    return out


def _event_handler(tracker: _Tracker, on_event: Callable[[dict], None] | None) -> Callable[[Any], None]:
    """The subscriber of the workers' events: feeds the tracker, then ``on_event`` with the bare message."""

    def handler(event: Any) -> None:
        tracker.on_event(event)
        if on_event is not None:
            msg = event[1] if isinstance(event, tuple) else event
            on_event(msg)

    return handler


def _submit(cl, cohort: Cohort, stages: dict[str, list[str]], out: Path, opts: BatchOptions,
            token: str) -> dict[Any, tuple[str, str]]:
    """One task per (case, stage), each case's stages chained (a task gets its predecessor's result)."""
    futures: dict[Any, tuple[str, str]] = {}
    for case in cohort.cases:
        prev = None
        for stage in stages[case.name]:
            f = cl.submit(stage_task, case, stage, str(out / case.name), prev, opts.lock_wait,
                          key=f"{stage}-{case.name}-{token}", retries=opts.retries)
            futures[f] = (case.name, stage)
            prev = f
    return futures


def _task_result(f, case: str, stage: str) -> TaskResult:
    """What a finished future did: its task's own result, or ``crashed`` with the exception.

    ``f.result()``, not the future's status: a worker killed after a task finished loses the
    result it held, and the scheduler computes it again; the status then reads "pending" for a
    task that did not fail, and the result is still to come."""
    try:
        return _result_from(case, stage, f.result())
    except Exception as exc:  # crashed through every retry (or an upstream crash propagated)
        return TaskResult(case, stage, "crashed", error=f"{type(exc).__name__}: {exc}")


def _wait_all(futures: dict[Any, tuple[str, str]], tracker: _Tracker, on_update: Callable[[_Tracker], None] | None,
              dask_wait: Callable) -> None:
    """Record each task in ``tracker`` as it finishes (``on_update`` every ~0.5 s); on any exception,
    Ctrl-C included, cancel the tasks still pending."""
    pending = set(futures)
    try:
        while pending:
            try:
                done, pending = dask_wait(list(pending), timeout=0.5, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done = set()
            pending = set(pending)
            for f in done:
                tracker.finish(_task_result(f, *futures[f]))
            if on_update is not None:
                on_update(tracker)
    except BaseException:
        for f in pending:
            f.cancel()
        raise


def _case_status(tracker: _Tracker) -> dict[str, str]:
    """Per case: ``ok`` when each of its stages ran or was up to date, else ``failed``."""
    status = {}
    for c in tracker.cases:
        st = [tracker.results[(c, s)].status for s in tracker.stages[c]]
        status[c] = "ok" if all(s in ("ran", "skipped") for s in st) else "failed"
    return status


def run_batch(cohort: Cohort, out_dir: str | os.PathLike, opts: BatchOptions | None = None, *,
              on_update: Callable[[_Tracker], None] | None = None,
              on_event: Callable[[dict], None] | None = None,
              on_ready: Callable[[str | None], None] | None = None,
              client=None) -> BatchResult:
    """Run every case of ``cohort`` into ``out_dir/<case>/`` and return what each task did.

    Args:
        cohort: the parsed manifest.
        out_dir: the cohort folder (``runs/COHORT``); locked while the batch runs.
        opts: engine options.
        on_update: called about twice a second with the tracker (progress display).
        on_event: called with each worker event (``{"case", "stage", "event": "start", "pid"}``).
        on_ready: called with the dashboard link once the cluster is up.
        client: an existing ``distributed.Client`` (tests); otherwise one is opened from ``opts``.
    """
    from distributed import wait as dask_wait

    from pipeline.runfolder import lock_run_folder

    opts = opts or BatchOptions()
    out = _cohort_folder(out_dir)
    stages = {c.name: case_stages(c) for c in cohort.cases}
    names = [c.name for c in cohort.cases]
    tracker = _Tracker(names, stages)
    token = f"{int(time.time() * 1000):x}"
    # the cohort folder is locked too: a second batch on it refuses (or waits with --wait)
    with lock_run_folder(out) as _lock, \
            (contextlib.nullcontext(client) if client is not None else open_client(opts)) as cl:
        info = cl.scheduler_info()
        n_workers = len(info.get("workers", {}))
        dashboard = cl.dashboard_link if opts.dashboard or client is not None else None
        log.info("batch: %d cases, %d tasks on %d workers (%s); dashboard %s", len(names),
                 sum(map(len, stages.values())), n_workers, info.get("address", "?"), dashboard or "off")
        if on_ready is not None:
            on_ready(dashboard)
        cl.subscribe_topic(TOPIC, _event_handler(tracker, on_event))
        t0 = time.time()
        futures = _submit(cl, cohort, stages, out, opts, token)
        try:
            _wait_all(futures, tracker, on_update, dask_wait)
        finally:
            with contextlib.suppress(Exception):
                cl.unsubscribe_topic(TOPIC)
        wall = time.time() - t0
    return BatchResult(out, names, stages, dict(tracker.results), wall, n_workers,
                       opts.scheduler or "embedded LocalCluster", dashboard, _case_status(tracker))
