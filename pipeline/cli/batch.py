"""``endorecon batch``: every case of a cohort manifest through the pipeline on Dask, and a cohort report.

    endorecon batch cohort.yaml --out runs/COHORT [--scheduler tcp://host:8786] [--workers N]
                                [--stage-threads T] [--retries K]

Exit codes: 0 every case finished; 3 some case failed (see cohort.html); 2 a mistake in the
manifest or options (one line); 130 interrupted (the same command resumes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HELP = "run every case of a cohort manifest (cohort.yaml) on Dask, with a cohort report (cohort.html/csv/json)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("manifest", type=Path, metavar="cohort.yaml", help="cohort manifest (defaults: + cases:); see docs/batch.md")
    p.add_argument("--out", type=Path, required=True, metavar="runs/COHORT", help="cohort folder: one run folder per case")
    p.add_argument("--scheduler", metavar="ADDRESS", help="existing Dask scheduler (tcp://host:8786); default: a local cluster")
    p.add_argument("--workers", type=int, metavar="N", help="local cluster workers (default: CPU cores / stage threads)")
    p.add_argument("--stage-threads", type=int, default=1, metavar="T",
                   help="CPU threads of each stage (sfm, dense, register); each worker runs one stage at a time (default 1)")
    p.add_argument("--retries", type=int, default=1, metavar="K",
                   help="retries of a task whose worker crashed or died (user-level failures are final; default 1)")
    p.add_argument("--no-dashboard", action="store_true", help="do not serve the Dask dashboard of the local cluster")


class _Display:
    """Live per-case / per-stage table (rich) on a terminal; one log line per finished task otherwise."""

    SYMBOL = {"pending": "[dim]·[/]", "running": "[yellow]▶[/]", "ran": "[green]✓[/]", "skipped": "[cyan]=[/]",
              "failed": "[red]✗[/]", "upstream-failed": "[dim]-[/]", "crashed": "[red]![/]"}

    def __init__(self, log, live: bool, header: str):
        self.log, self.header = log, header
        self.reported: set = set()
        self.live = None
        if live:
            from rich.console import Console
            from rich.live import Live

            self.live = Live(console=Console(stderr=True), refresh_per_second=2, transient=False)

    def __enter__(self):
        if self.live is not None:
            self.live.__enter__()
        return self

    def __exit__(self, *exc):
        if self.live is not None:
            self.live.__exit__(*exc)

    def _table(self, tr):
        from rich.table import Table

        all_stages = [s for s in ("frames", "sfm", "dense", "ct", "register", "evaluate", "report")
                      if any(s in st for st in tr.stages.values())]
        n_done = len(tr.results)
        total = sum(map(len, tr.stages.values()))
        t = Table(title=f"{self.header}  ({n_done}/{total} tasks)", title_justify="left")
        t.add_column("case")
        for s in all_stages:
            t.add_column(s, justify="center")
        now = time.time()
        for c in tr.cases:
            cells = []
            for s in all_stages:
                if s not in tr.stages[c]:
                    cells.append("")
                    continue
                st = tr.state[(c, s)]
                cell = self.SYMBOL.get(st, st)
                if st == "running" and (c, s) in tr.started:
                    cell += f" {now - tr.started[(c, s)]:.0f}s"
                elif st == "ran":
                    cell += f" {tr.results[(c, s)].stage_s:.1f}s"
                cells.append(cell)
            t.add_row(c, *cells)
        t.caption = "✓ ran  = up to date  ✗ failed  - skipped (earlier stage failed)  ! crashed  ▶ running"
        return t

    def update(self, tr) -> None:
        if self.live is not None:
            self.live.update(self._table(tr))
            return
        with tr.guard:
            new = [r for k, r in tr.results.items() if k not in self.reported]
            self.reported.update((r.case, r.stage) for r in new)
        for r in new:
            what = {"ran": f"done in {r.stage_s:.1f} s", "skipped": "up to date"}.get(r.status, r.status)
            extra = f": {r.error}" if r.error and r.status != "upstream-failed" else ""
            self.log.info("%-12s %-8s %s%s", r.case, r.stage, what, extra)


def main(args: argparse.Namespace, cfg) -> int:
    from pipeline.batch.engine import BatchOptions, run_batch
    from pipeline.batch.manifest import load_manifest, thread_overrides
    from pipeline.batch.report import write_batch_report
    from pipeline.errors import UserError
    from pipeline.log import _state, get_logger

    log = get_logger("pipeline.batch")
    if args.stage_threads < 1:
        raise UserError("--stage-threads must be at least 1")
    if args.workers is not None and args.workers < 1:
        raise UserError("--workers must be at least 1")
    if args.retries < 0:
        raise UserError("--retries must be 0 or more")
    if args.scheduler and args.workers:
        raise UserError("--workers sizes the local cluster; with --scheduler the cluster's own workers run the tasks")
    cohort = load_manifest(args.manifest, cfg, thread_overrides(args.stage_threads))
    opts = BatchOptions(scheduler=args.scheduler, workers=args.workers, stage_threads=args.stage_threads,
                        retries=args.retries, dashboard=not args.no_dashboard)
    live = sys.stderr.isatty() and not _state["quiet"]
    header = f"cohort {args.out.name}: {len(cohort.cases)} cases"
    display = _Display(log, live, header)

    with display:
        result = run_batch(cohort, args.out, opts, on_update=display.update)
    paths, batch_info = write_batch_report(result, opts)
    failed = result.failed_cases
    log.info("batch: %d of %d cases finished (%d stages ran, %d up to date) in %.1f s on %d workers",
             len(result.cases) - len(failed), len(result.cases), batch_info["tasks_ran"], batch_info["tasks_up_to_date"],
             result.wall_s, result.workers)
    for c in failed:
        err = next((result.tasks[(c, s)].error for s in result.stages[c] if result.tasks[(c, s)].error), "")
        log.error("case %s failed: %s", c, err)
    log.info("cohort report: %s", paths["html"])
    return 3 if failed else 0
