"""``endorecon config``: show the resolved configuration or the defaults, or describe keys."""

from __future__ import annotations

import argparse
import sys

HELP = "print the resolved configuration (after --config and --set), the defaults, or key descriptions"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--defaults", action="store_true", help="print the generated configs/default.yaml text")
    p.add_argument("--describe", metavar="PREFIX", nargs="?", const="",
                   help="list keys (optionally under PREFIX) with their descriptions")


def main(args: argparse.Namespace, cfg) -> int:
    from pipeline.config import defaults_yaml, dump_yaml, iter_fields

    if args.defaults:
        sys.stdout.write(defaults_yaml())
    elif args.describe is not None:
        for key, _cls, doc in iter_fields():
            if key.startswith(args.describe):
                sys.stdout.write(f"{key}: {doc or ''}\n")
    else:
        sys.stdout.write(dump_yaml(cfg, comments=False))
    return 0
