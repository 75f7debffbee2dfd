"""``endorecon demo``: build a small built-in phantom (video + CT) and run the whole pipeline on it.

The work is :func:`pipeline.demo.run_demo`; its preset is :data:`pipeline.demo.DEMO_PRESET`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "make a small phantom (video + CT) and run the whole pipeline on it, with accuracy against ground truth"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="run folder (default runs/demo; a rerun resumes)")
    p.add_argument("--force", action="append", default=[], metavar="STAGE", help="rerun STAGE and what follows")


def main(args: argparse.Namespace, cfg) -> int:
    from pipeline.cli.common import summarise
    from pipeline.config import load_config
    from pipeline.demo import DEMO_PRESET, run_demo
    from pipeline.log import get_logger

    cfg = load_config(args.config, args.overrides, base=DEMO_PRESET)
    result = run_demo(cfg, args.out, args.force)
    summarise(result, get_logger("pipeline.demo"))
    rg = result.summaries.get("register") or {}
    return 0 if rg.get("success", False) else 3
