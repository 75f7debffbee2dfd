"""One logger for the package and rich progress bars.

Library code never prints: it logs through :func:`get_logger` and wraps long loops in
:func:`progress`. The CLI decides the verbosity (``-v``/``-q``).
"""

from __future__ import annotations

import logging
import sys
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

_ROOT = "pipeline"
_state = {"quiet": False}


def get_logger(name: str = _ROOT) -> logging.Logger:
    """Logger under the package root (``pipeline.*``)."""
    if not name.startswith(_ROOT):
        name = f"{_ROOT}.{name}"
    return logging.getLogger(name)


def setup_logging(verbosity: int = 0) -> None:
    """Configure the package logger: -1 quiet (warnings), 0 info, >=1 debug."""
    from rich.logging import RichHandler

    level = logging.WARNING if verbosity < 0 else logging.DEBUG if verbosity > 0 else logging.INFO
    _state["quiet"] = verbosity < 0
    root = logging.getLogger(_ROOT)
    root.handlers.clear()
    handler = RichHandler(show_path=False, rich_tracebacks=False, markup=False)
    handler.setFormatter(logging.Formatter("%(message)s"))
    root.addHandler(handler)
    root.setLevel(level)
    root.propagate = False


def progress(iterable: Iterable[T], total: int | None = None, desc: str = "") -> Iterator[T]:
    """Iterate with a rich progress bar on an interactive stderr; plain iteration otherwise."""
    if _state["quiet"] or not sys.stderr.isatty():
        yield from iterable
        return
    from rich.progress import track

    yield from track(iterable, total=total, description=desc, transient=True)
