"""The ``endorecon`` command: a thin layer over importable functions.

One module per command in this package (``pipeline.cli.<command>``), each with ``HELP``,
``add_arguments(parser)`` and ``main(args, cfg)``; the work lives in the stages' ``run()``.
Global options (``--config FILE``, ``--set key=value``, ``-v``/``-q``) may stand before or after
the sub-command. A user mistake prints one line that says what to do and exits with 2; an
interruption exits with 130 and the same command resumes.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Sequence

from pipeline import __version__
from pipeline.errors import UserError

#: sub-command -> module with HELP, add_arguments(parser) and main(args, cfg); a command that runs
#: one stage has the stage's name
COMMANDS: dict[str, str] = {
    "run": "pipeline.cli.run",
    "demo": "pipeline.cli.demo",
    "phantom": "pipeline.cli.phantom",
    "reconstruct": "pipeline.cli.reconstruct",
    "ct": "pipeline.cli.ct",
    "register": "pipeline.cli.register",
    "report": "pipeline.cli.report",
    "export": "pipeline.cli.export",
    "config": "pipeline.cli.config",
    "batch": "pipeline.cli.batch",
    "phantom-cohort": "pipeline.cli.phantom_cohort",
}

#: earlier names of commands, still accepted
ALIASES: dict[str, tuple[str, ...]] = {
    "ct": ("ct-mesh",),
    "report": ("errormap",),
}


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2) instead of usage dumps."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class _Commands(argparse._SubParsersAction):
    """Sub-commands whose usage and error lines name the command as typed, an alias included
    (argparse names the first name only: ``endorecon ct-mesh`` would say ``endorecon ct: error``)."""

    def __call__(self, parser, namespace, values, option_string=None):  # type: ignore[override]
        sub = self._name_parser_map.get(values[0]) if values else None
        if sub is not None:
            sub.prog = f"{self._prog_prefix} {values[0]}"
        super().__call__(parser, namespace, values, option_string)


def _common(parser: argparse.ArgumentParser, suppress: bool) -> None:
    d = (lambda v: argparse.SUPPRESS) if suppress else (lambda v: v)
    g = parser.add_argument_group("global options")
    g.add_argument("--config", metavar="FILE", type=Path, default=d(None),
                   help="YAML configuration (partial is fine; defaults: configs/default.yaml)")
    g.add_argument("--set", metavar="KEY=VALUE", action="append", dest="overrides", default=d([]),
                   help="override one config key, e.g. --set dense.backend=torch (repeatable)")
    g.add_argument("-v", "--verbose", action="count", default=d(0), help="more log output (debug; tracebacks on errors)")
    g.add_argument("-q", "--quiet", action="store_true", default=d(False), help="only warnings and errors")
    g.add_argument("--wait", action="store_true", default=d(False),
                   help="when another run is using the run folder, wait for it to finish instead of refusing")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="endorecon",
        description="Endoscope video -> dense 3-D reconstruction -> registration to CT -> error maps.",
    )
    parser.add_argument("--version", action="version", version=f"endorecon {__version__}")
    _common(parser, suppress=False)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser, action=_Commands)
    for name, module_name in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:  # command not built in this version
                continue
            raise
        p = sub.add_parser(name, aliases=ALIASES.get(name, ()), help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        _common(p, suppress=True)
        p.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run the sub-command; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help(sys.stderr)
        return 2
    from pipeline.config import load_config
    from pipeline.log import get_logger, setup_logging

    verbosity = -1 if args.quiet else args.verbose
    setup_logging(verbosity)
    from pipeline.runfolder import set_default_wait

    set_default_wait(bool(args.wait))  # for main() called twice in one process too
    try:
        from pipeline.io_utils import check_output_dir

        for dest, option in (("out", "--out"), ("slicer", "--slicer")):  # every command's output folder, before any work
            check_output_dir(getattr(args, dest, None), option)
        cfg = load_config(args.config, args.overrides)
        return int(args._module.main(args, cfg) or 0)
    except UserError as exc:
        if args.verbose:
            get_logger().exception("error")
        print(f"endorecon: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("endorecon: interrupted; run the same command again to resume from the last finished stage", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and closed: not an error
        sys.stderr.close()
        return 0
    except MemoryError:
        print("endorecon: error: out of memory; lower frames.max_frames or dense resolution with --set", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug, not a user mistake: say so, keep it short unless -v
        if args.verbose:
            raise
        print(f"endorecon: internal error: {type(exc).__name__}: {exc} (rerun with -v for the traceback and report it)",
              file=sys.stderr)
        return 1


def entrypoint() -> None:
    """Console-script entry point."""
    sys.exit(main())

