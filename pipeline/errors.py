"""Exceptions that the CLI turns into one-line messages (exit code 2), never tracebacks.

Library code raises these; only the CLI exits. A message names the file or key involved and
says what to do about it.
"""

from __future__ import annotations


class UserError(ValueError):
    """A mistake the user can fix: bad input file, bad option, bad configuration."""


class ConfigError(UserError):
    """An unknown key, a wrong type or an out-of-range value in the configuration."""


class InputError(UserError):
    """An input file is missing, unreadable, corrupt or physically implausible."""


class StageFailed(UserError):
    """A stage ran but could not produce a usable result (e.g. SfM registered too few frames)."""

    def __init__(self, stage: str, message: str):
        super().__init__(f"[{stage}] {message}")
        self.stage = stage


def yaml_problem(exc: Exception) -> str:
    """A YAML parser error as one line: what is wrong and where (line, column; 1-based)."""
    problem = getattr(exc, "problem", None)
    mark = getattr(exc, "problem_mark", None)
    if problem and mark is not None:
        return f"{problem} at line {mark.line + 1}, column {mark.column + 1}"
    return " ".join(str(exc).split())
