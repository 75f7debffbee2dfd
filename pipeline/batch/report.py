"""The cohort report: ``cohort.json``, ``cohort.csv`` and ``cohort.html`` (one row per case).

Every figure is read back from the case folders (``run.json``, the stages' summaries,
``report/metrics.json``, ``report/errors.csv``), so the report describes what is on disk, also
for cases that an earlier batch finished.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io_utils import atomic_path, write_json, write_text
from pipeline.log import get_logger

log = get_logger(__name__)

#: columns of ``cohort.csv`` (time per stage columns follow: ``<stage>_s``)
COLUMNS = (
    "case", "status", "failed_stage", "error", "frames_registered", "frames_total", "fragments", "dense_points",
    "registration_success", "scale", "rms_mm", "inlier_fraction", "coverage_percent", "median_error_mm",
    "p95_error_mm", "gt_camera_rms_mm", "gt_median_distance_mm", "total_s", "report_html", "diagnostics",
)


def _read(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def case_row(case_dir: Path, stages: list[str], task_status: dict[str, str] | None = None,
             task_errors: dict[str, str] | None = None) -> dict:
    """One row of the cohort table for the case folder ``case_dir`` (stages in run order)."""
    state = _read(case_dir / "run.json")
    recs = state.get("stages", {})
    summ = {s: (recs.get(s) or {}).get("summary") or {} for s in stages}
    row: dict[str, Any] = {c: None for c in COLUMNS}
    row["case"] = case_dir.name
    failed = next((s for s in stages if (recs.get(s) or {}).get("status") != "done"), None)
    task_status, task_errors = task_status or {}, task_errors or {}
    if failed is None:
        row["status"] = "ok"
    else:
        row["status"] = "failed"
        row["failed_stage"] = failed
        rec = recs.get(failed) or {}
        err = rec.get("error") or task_errors.get(failed) or ""
        if not err:  # never started: a crash of the task itself, or an upstream stage's failure
            err = next((task_errors[s] for s in stages if task_errors.get(s)), "did not run")
        row["error"] = err
        row["diagnostics"] = rec.get("diagnostics")
    sf, de, rg = summ.get("sfm", {}), summ.get("dense", {}), summ.get("register", {})
    row["frames_registered"], row["frames_total"] = sf.get("registered"), sf.get("total")
    frags = sf.get("fragments", sf.get("num_models"))
    row["fragments"] = len(frags) if isinstance(frags, list) else frags
    row["dense_points"] = de.get("num_points")
    if rg:
        row["registration_success"] = bool(rg.get("success"))
        row["scale"], row["rms_mm"], row["inlier_fraction"] = _num(rg.get("scale")), _num(rg.get("rms_mm")), _num(rg.get("inlier_fraction"))
    metrics = _read(case_dir / "report" / "metrics.json") if "report" in stages and failed != "report" else {}
    if metrics.get("mode") == "ct":
        row["coverage_percent"] = _num(metrics.get("coverage_percent"))
        row["median_error_mm"], row["p95_error_mm"] = _num(metrics.get("median_mm")), _num(metrics.get("p95_mm"))
    ev = summ.get("evaluate", {})
    row["gt_camera_rms_mm"] = _num(ev.get("camera_centre_rms_mm"))
    row["gt_median_distance_mm"] = _num(ev.get("median_abs_distance_to_truth_mm"))
    total = 0.0
    for s in stages:
        sec = _num((recs.get(s) or {}).get("seconds")) if (recs.get(s) or {}).get("status") == "done" else None
        row[f"{s}_s"] = round(sec, 3) if sec is not None else None
        total += sec or 0.0
    row["total_s"] = round(total, 3)
    if (case_dir / "report" / "report.html").exists() and failed is None:
        row["report_html"] = f"{case_dir.name}/report/report.html"
    return row


def _abs_errors(case_dir: Path, max_n: int = 20_000) -> np.ndarray | None:
    """|signed distance| of the case's cloud to CT (``report/errors.csv``), subsampled."""
    path = case_dir / "report" / "errors.csv"
    if not path.exists():
        return None
    try:
        with open(path, encoding="utf-8") as fh:
            header = fh.readline().strip().split(",")
        col = header.index("signed_distance_mm")
        d = np.loadtxt(path, delimiter=",", skiprows=1, usecols=[col], ndmin=1)
    except (OSError, ValueError):
        return None
    d = np.abs(d[np.isfinite(d)])
    if d.size > max_n:
        d = d[np.linspace(0, d.size - 1, max_n).astype(int)]
    return d


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _plots(out: Path, rows: list[dict], stages_all: list[str]) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plots = []
    errs = [(r["case"], _abs_errors(out / r["case"])) for r in rows]
    errs = [(c, e) for c, e in errs if e is not None and e.size]
    if errs:
        fig, ax = plt.subplots(figsize=(max(4, 0.6 * len(errs) + 2), 3.2))
        ax.boxplot([e for _, e in errs], showfliers=False)
        ax.set_xticks(range(1, len(errs) + 1), [c for c, _ in errs], rotation=45, ha="right")
        ax.set_ylabel("|cloud to CT| (mm)")
        ax.set_title("Error distribution per case (whiskers 1.5 IQR)")
        plots.append(("Error distributions", _png(fig)))
    reg = [r for r in rows if r["registration_success"] is not None and r["coverage_percent"] is not None]
    if reg:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        for ok, colour, marker in ((True, "tab:green", "o"), (False, "tab:red", "x")):
            sel = [r for r in reg if r["registration_success"] is ok]
            if sel:
                ax.scatter([r["coverage_percent"] for r in sel], [r["median_error_mm"] or 0 for r in sel], c=colour,
                           marker=marker, label="registered" if ok else "registration failed")
                for r in sel:
                    ax.annotate(r["case"], (r["coverage_percent"], r["median_error_mm"] or 0), fontsize=7)
        ax.set_xlabel("CT coverage (%)")
        ax.set_ylabel("median |error| (mm)")
        ax.set_title("Registration success vs coverage")
        ax.legend(fontsize=7)
        plots.append(("Success vs coverage", _png(fig)))
    if rows:
        fig, ax = plt.subplots(figsize=(max(4, 0.6 * len(rows) + 2), 3.2))
        bottom = np.zeros(len(rows))
        for s in stages_all:
            vals = np.array([r.get(f"{s}_s") or 0.0 for r in rows])
            if vals.any():
                ax.bar(range(len(rows)), vals, bottom=bottom, label=s)
                bottom += vals
        ax.set_xticks(range(len(rows)), [r["case"] for r in rows], rotation=45, ha="right")
        ax.set_ylabel("seconds")
        ax.set_title("Time per stage")
        if bottom.any():
            ax.legend(fontsize=7, ncol=2)
        plots.append(("Time per stage", _png(fig)))
    return plots


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_cohort_report(out_dir: str | os.PathLike, case_stages: dict[str, list[str]], *,
                        batch: dict | None = None, task_status: dict | None = None,
                        task_errors: dict | None = None) -> dict[str, Path]:
    """Write ``cohort.json``, ``cohort.csv`` and ``cohort.html`` into ``out_dir``; returns their paths.

    Args:
        out_dir: the cohort folder (one sub-folder per case).
        case_stages: per case name, its stages in run order.
        batch: facts about the batch (wall time, workers, scheduler, per-task timings) for cohort.json.
        task_status / task_errors: per case, per stage, what the batch's tasks reported (errors of
            tasks that crashed before the stage could record anything).
    """
    out = Path(out_dir)
    task_status, task_errors = task_status or {}, task_errors or {}
    rows = [case_row(out / name, st, task_status.get(name), task_errors.get(name)) for name, st in case_stages.items()]
    stages_all = [s for s in ("frames", "sfm", "dense", "ct", "register", "evaluate", "report")
                  if any(s in st for st in case_stages.values())]
    columns = [*COLUMNS[:-3], *(f"{s}_s" for s in stages_all), *COLUMNS[-3:]]
    paths = {"json": out / "cohort.json", "csv": out / "cohort.csv", "html": out / "cohort.html"}
    n_ok = sum(r["status"] == "ok" for r in rows)
    summary = {"cases": len(rows), "ok": n_ok, "failed": len(rows) - n_ok,
               "registered": sum(bool(r["registration_success"]) for r in rows)}
    write_json(paths["json"], {"summary": summary, "batch": batch or {}, "columns": columns, "cases": rows})
    with atomic_path(paths["csv"]) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    plots = _plots(out, rows, stages_all)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns if c not in ("report_html", "diagnostics")) + "<th>report</th>"
    body = []
    for r in rows:
        cls = "ok" if r["status"] == "ok" else "failed"
        cells = []
        for c in columns:
            if c in ("report_html", "diagnostics"):
                continue
            cells.append(f"<td>{html.escape(_fmt(r.get(c)))}</td>")
        link = (f'<a href="{html.escape(r["report_html"])}">report.html</a>' if r["report_html"] else
                (f'<a href="{html.escape(os.path.relpath(r["diagnostics"], out))}">diagnostics</a>' if r["diagnostics"] else ""))
        body.append(f'<tr class="{cls}">{"".join(cells)}<td>{link}</td></tr>')
    info = batch or {}
    facts = ", ".join(f"{html.escape(str(k))}: {html.escape(_fmt(v))}" for k, v in info.items()
                      if not isinstance(v, (dict, list)))
    imgs = "".join(f'<figure><img src="data:image/png;base64,{b64}" alt="{html.escape(t)}"><figcaption>{html.escape(t)}'
                   f"</figcaption></figure>" for t, b64 in plots)
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>endorecon cohort {html.escape(out.name)}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }}
table {{ border-collapse: collapse; font-size: 12px; }}
th, td {{ border: 1px solid #ccc; padding: 3px 6px; text-align: right; }}
th {{ background: #f2f2f2; position: sticky; top: 0; }}
td:first-child, td:nth-child(2), td:nth-child(3), td:nth-child(4) {{ text-align: left; }}
tr.failed td {{ background: #fde8e8; }}
td:nth-child(4) {{ max-width: 28em; white-space: normal; text-align: left; }}
figure {{ display: inline-block; margin: 0.5em; }}
</style></head><body>
<h1>Cohort {html.escape(out.name)}</h1>
<p>{summary['cases']} cases: {summary['ok']} finished, {summary['failed']} failed; {summary['registered']} registered to CT.</p>
<p>{facts}</p>
<table><thead><tr>{head}</tr></thead><tbody>
{''.join(body)}
</tbody></table>
<p>Times are per stage as recorded in each case's run.json (a stage finished by an earlier batch keeps its time).
Errors are |cloud-to-CT distance| after registration (report/errors.csv). Data: cohort.csv, cohort.json.</p>
{imgs}
</body></html>
"""
    write_text(paths["html"], page)
    return paths


def write_batch_report(result, opts) -> tuple[dict[str, Path], dict]:
    """The cohort report of a :class:`~pipeline.batch.engine.BatchResult`; returns (paths, batch facts)."""
    import statistics

    tasks = list(result.tasks.values())
    batch_info = {
        "wall_s": round(result.wall_s, 2), "workers": result.workers, "scheduler": result.scheduler,
        "dashboard": result.dashboard, "stage_threads": opts.stage_threads, "retries": opts.retries,
        "tasks": len(tasks), "tasks_ran": sum(t.status == "ran" for t in tasks),
        "tasks_up_to_date": sum(t.status == "skipped" for t in tasks),
        "tasks_failed": sum(t.status in ("failed", "crashed") for t in tasks),
        "median_task_overhead_s": round(statistics.median([t.overhead_s for t in tasks]), 3) if tasks else None,
        "task_timings": [{"case": t.case, "stage": t.stage, "status": t.status, "stage_s": round(t.stage_s, 3),
                          "task_s": round(t.task_s, 3), "t_start": t.t_start, "t_end": t.t_end,
                          "worker_pid": t.worker_pid, "host": t.host, "error": t.error} for t in tasks],
    }
    paths = write_cohort_report(
        result.out_dir, result.stages, batch=batch_info,
        task_status={c: {s: result.tasks[(c, s)].status for s in st} for c, st in result.stages.items()},
        task_errors={c: {s: result.tasks[(c, s)].error for s in st if result.tasks[(c, s)].error}
                     for c, st in result.stages.items()},
    )
    return paths, batch_info
