"""``endorecon batch`` on a real Dask LocalCluster (2 worker processes) with a 4-case phantom cohort.

One batch covers: every finished case's report, a corrupt video failing alone with its error in
the cohort report, and a worker killed with ``kill -9`` in the middle of a dense stage (the task is
retried, the lock and temporaries of the dead try are taken over, nothing is lost). A second
``batch`` command with nothing changed then does no stage work.
"""

from __future__ import annotations

import json
import os
import signal
import threading

import pytest
import yaml

from tests.e2e.conftest import run_cli

distributed = pytest.importorskip("distributed")

#: small and fast stage settings for the tiny phantoms (the same for both batches)
SETTINGS = ["dense.preset=fast", "dense.poisson_depth=5", "report.png_views=1", "report.png_size_px=200",
            "report.html_max_points=5000", "report.html_max_faces=5000"]


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    from pipeline.batch.phantoms import PhantomCohortOptions, make_phantom_cohort

    root = tmp_path_factory.mktemp("cohort")
    make_phantom_cohort(root, PhantomCohortOptions(cases=3, frames=12, width=160, height=128, path_length_mm=6.0, ct="mesh"))
    data = yaml.safe_load((root / "cohort.yaml").read_text())
    for case in data["cases"][1:]:  # one case with CT is enough to exercise ct/register/report-with-CT
        case.pop("ct")
    (root / "broken.mp4").write_bytes(os.urandom(4096))  # a corrupt video
    data["cases"].append({"name": "broken", "video": "broken.mp4", "intrinsics": "case_00/intrinsics.yaml"})
    data["defaults"] = {"set": SETTINGS}
    (root / "cohort.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return root / "cohort.yaml"


@pytest.fixture(scope="module")
def first_batch(cohort, tmp_path_factory):
    from distributed import Client, LocalCluster

    from pipeline.batch.engine import BatchOptions, environ_kept, run_batch
    from pipeline.batch.manifest import load_manifest, thread_overrides
    from pipeline.batch.report import write_batch_report

    out = tmp_path_factory.mktemp("runs") / "COHORT"
    opts = BatchOptions(workers=2, retries=2, dashboard=False)
    killed: dict = {}
    lock = threading.Lock()

    def kill_first_dense(msg: dict) -> None:  # kill -9 the worker process as it starts a dense stage
        with lock:
            if msg.get("stage") == "dense" and msg.get("event") == "start" and not killed:
                killed.update(case=msg["case"], pid=msg["pid"])
                os.kill(msg["pid"], signal.SIGKILL)

    with environ_kept(), LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        result = run_batch(load_manifest(cohort, None, thread_overrides(1)), out, opts, on_event=kill_first_dense,
                           client=client)
    paths, info = write_batch_report(result, opts)
    return out, result, killed, paths


def test_all_reports_written_and_the_corrupt_case_fails_alone(first_batch):
    out, result, _, paths = first_batch
    errors = {k: r.error for k, r in result.tasks.items() if r.error}
    assert result.case_status == {"case_00": "ok", "case_01": "ok", "case_02": "ok", "broken": "failed"}, errors
    for case in ("case_00", "case_01", "case_02"):
        assert (out / case / "report" / "report.html").stat().st_size > 1000
    assert (out / "case_00" / "register" / "registration.json").exists()
    rows = {r["case"]: r for r in json.loads(paths["json"].read_text())["cases"]}
    assert rows["broken"]["status"] == "failed" and rows["broken"]["failed_stage"] == "frames"
    assert "broken.mp4" in rows["broken"]["error"]  # the error names the file
    assert rows["case_00"]["frames_registered"] >= 10 and rows["case_00"]["dense_points"] > 0
    assert rows["case_00"]["registration_success"] is not None and rows["case_00"]["median_error_mm"] is not None
    assert rows["case_01"]["registration_success"] is None  # no CT
    html = paths["html"].read_text()
    assert 'href="case_01/report/report.html"' in html and "broken.mp4" in html and "data:image/png;base64" in html
    csv_lines = paths["csv"].read_text().splitlines()
    assert len(csv_lines) == 5 and csv_lines[0].startswith("case,status")
    # the later stages of the broken case were not tried; the other cases' stages all ran
    assert {result.tasks[("broken", s)].status for s in result.stages["broken"][1:]} == {"upstream-failed"}


def test_killed_worker_task_is_retried_and_nothing_is_lost(first_batch):
    out, result, killed, _ = first_batch
    assert killed, "no dense stage started"
    retried = result.tasks[(killed["case"], "dense")]
    assert retried.status == "ran" and retried.worker_pid != killed["pid"]
    case_dir = out / killed["case"]
    state = json.loads((case_dir / "run.json").read_text())
    assert all(rec["status"] == "done" for rec in state["stages"].values())
    assert (case_dir / "dense" / "cloud.ply").stat().st_size > 0
    for case in ("case_00", "case_01", "case_02"):
        assert not list((out / case).glob(".*.tmp")) and not (out / case / "run.lock").exists()
    assert not (out / "run.lock").exists()


def test_second_batch_with_nothing_changed_does_no_stage_work(first_batch, cohort):
    out, result, _, _ = first_batch
    before = {c: json.loads((out / c / "run.json").read_text())["stages"] for c in ("case_00", "case_01", "case_02")}
    proc = run_cli("batch", cohort, "--out", out, "--workers", "2", "--no-dashboard", timeout=300)
    assert proc.returncode == 3, proc.stderr[-3000:]  # the broken case still fails
    info = json.loads((out / "cohort.json").read_text())["batch"]
    assert info["tasks_ran"] == 0 and info["tasks_up_to_date"] == info["tasks"] - len(result.stages["broken"])
    for c, stages in before.items():
        after = json.loads((out / c / "run.json").read_text())["stages"]
        assert {s: r.get("finished") for s, r in after.items()} == {s: r.get("finished") for s, r in stages.items()}
    assert "broken" in (proc.stdout + proc.stderr)


def test_the_embedded_cluster_leaves_this_process_environment_as_it_was():
    from pipeline.batch.engine import BatchOptions, open_client

    before = dict(os.environ)
    with open_client(BatchOptions(workers=1, dashboard=False)) as client:
        # the workers do get the stage threads
        assert client.run(lambda: os.environ.get("OMP_NUM_THREADS")) == {w: "1" for w in client.scheduler_info()["workers"]}
    assert dict(os.environ) == before
