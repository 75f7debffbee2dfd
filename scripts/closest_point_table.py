#!/usr/bin/env python
"""Markdown table from the JSON lines of ``scripts/bench_closest_point.py``.

    .venv/bin/python scripts/bench_closest_point.py --only tube airway | tee /tmp/cp.txt
    grep '^JSON ' /tmp/cp.txt | cut -c6- > benchmarks/closest_point.json
    .venv/bin/python scripts/closest_point_table.py benchmarks/closest_point.json

One row per mesh, query set, engine and mode: thousand queries per second (best of the timed
repeats, median in brackets), the ratio against Open3D in the same run (same mesh, query set and
mode), build time and its ratio, bytes per triangle. Lines without an ``engine`` (the header with
versions and settings) are printed above the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _rows(path: Path) -> list[dict]:
    rows = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = line.strip()
        if line.startswith("JSON "):
            line = line[5:]
        if not line:
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            sys.exit(f"{path}:{n}: not a JSON line ({exc})")
    return rows


def _fmt(value: float | None, digits: int) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def table(rows: list[dict]) -> str:
    """The markdown text for ``rows`` (the parsed JSON lines)."""
    head = [r for r in rows if "engine" not in r]
    cases = [r for r in rows if "engine" in r and "queries_per_s" in r]
    peer = {(r["mesh"], r["queries"], r["mode"], r.get("threads")): r for r in cases if r["engine"] == "Open3D"}
    out = [f"Settings: `{json.dumps(h, sort_keys=True)}`\n" for h in head]
    out.append("| mesh | F | queries | engine | mode | threads | kq/s best (median) | × Open3D | build s | build × Open3D | B/tri |")
    out.append("|---|---:|---|---|---|---:|---:|---:|---:|---:|---:|")
    for r in cases:
        o3d = peer.get((r["mesh"], r["queries"], r["mode"], r.get("threads")))
        ratio = r["queries_per_s"] / o3d["queries_per_s"] if o3d and r is not o3d else None
        build = r.get("build_s")
        build_ratio = build / o3d["build_s"] if o3d and r is not o3d and build and o3d.get("build_s") else None
        engine = r["engine"] + (f" ({r['n_queries']} q)" if r.get("n_queries") and r["n_queries"] < 100_000 else "")
        median = r.get("queries_per_s_median")
        out.append(
            f"| {r['mesh']} | {r.get('n_faces', '')} | {r['queries']} | {engine} | {r['mode']} | {r.get('threads', '')} "
            f"| {r['queries_per_s'] / 1e3:.1f} ({_fmt(median and median / 1e3, 1)}) | {_fmt(ratio, 2)} "
            f"| {_fmt(build, 3)} | {_fmt(build_ratio, 2)} | {_fmt(r.get('bytes_per_triangle'), 0)} |"
        )
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("json", type=Path, help="file of JSON lines (with or without the 'JSON ' prefix)")
    args = p.parse_args(argv)
    if not args.json.is_file():
        sys.exit(f"{args.json} not found")
    sys.stdout.write(table(_rows(args.json)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
