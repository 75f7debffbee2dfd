"""Typed configuration: nested dataclasses, YAML files and ``--set key=value`` overrides.

The stage configs live beside their stages (``pipeline/<stage>/config.py``); :class:`Config`
composes them. Every field carries a docstring (the string literal under it) with its units;
``configs/default.yaml`` is generated from these dataclasses (``endorecon config --defaults``) and
a test keeps the two in sync. Unknown keys and wrong types raise :class:`ConfigError` naming the
key.

Example:
    >>> cfg = load_config(overrides=["dense.backend=torch", "register.max_iterations=50"])
    >>> cfg.register.max_iterations
    50
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable

import yaml

from pipeline.ct.config import CtConfig
from pipeline.dense.config import DenseConfig
from pipeline.errors import ConfigError, yaml_problem
from pipeline.frames.config import FramesConfig
from pipeline.nav.config import TrackerConfig
from pipeline.phantom.config import PhantomConfig
from pipeline.register.config import RegisterConfig
from pipeline.report.config import ReportConfig
from pipeline.sfm.config import SfmConfig

DEFAULTS_YAML = Path(__file__).resolve().parent.parent / "configs" / "default.yaml"


@dataclass
class Config:
    """The whole pipeline's configuration, one section per stage."""

    phantom: PhantomConfig = field(default_factory=PhantomConfig)
    """Digital phantom (``endorecon phantom`` and ``endorecon demo``)."""
    frames: FramesConfig = field(default_factory=FramesConfig)
    """Stage 1: keyframes, masks, undistortion."""
    sfm: SfmConfig = field(default_factory=SfmConfig)
    """Stage 2: structure from motion."""
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    """Stage 2b: navigation-tracker poses (metric scale, registration prior); runs with --tracker."""
    dense: DenseConfig = field(default_factory=DenseConfig)
    """Stage 3: dense multi-view stereo and surface."""
    ct: CtConfig = field(default_factory=CtConfig)
    """Stage 4: the CT target."""
    register: RegisterConfig = field(default_factory=RegisterConfig)
    """Stage 5: similarity ICP to CT."""
    report: ReportConfig = field(default_factory=ReportConfig)
    """Stage 6: error maps and report."""


# --------------------------------------------------------------------------- docstrings


@lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """Docstrings of a dataclass's fields (the string literal right under each field)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
        for node, nxt in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


# --------------------------------------------------------------------------- conversion


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``tp``; convert where lossless."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"config key '{key}': {value!r} is not {_type_name(tp)}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"config key '{key}': {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}' is a section; give a mapping, not {value!r}")
        return from_dict(tp, value, prefix=key)
    if origin in (list, tuple) or tp in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{key}': expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"config key '{key}': expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        items = [_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if (origin is tuple or tp is tuple) else items
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}': expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key '{key}': expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"config key '{key}': expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str) and value.strip().lower() in ("inf", "+inf", "-inf", "nan"):
            return float(value)
        raise ConfigError(f"config key '{key}': expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"config key '{key}': expected a string, got {value!r}")
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"config key '{key}': expected {_type_name(tp)}, got {value!r}")
    return value


@lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a (partial) mapping; missing keys keep their defaults."""
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in data if k not in names]
    if unknown:
        where = f"section '{prefix}'" if prefix else "the top level"
        full = f"{prefix}.{unknown[0]}" if prefix else str(unknown[0])
        raise ConfigError(f"unknown config key '{full}' in {where}; valid keys: {', '.join(names)}")
    kwargs = {}
    for name in names:
        if name in data:
            key = f"{prefix}.{name}" if prefix else name
            kwargs[name] = _coerce(data[name], hints[name], key)
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict:
    """Plain nested mapping of a config dataclass (tuples become lists)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    return plain(cfg)


def merge(base: dict, update: dict) -> dict:
    """Recursive dict merge (``update`` wins)."""
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_override(item: str) -> dict:
    """``'a.b.c=value'`` -> ``{'a': {'b': {'c': value}}}`` with the value parsed as YAML."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value, for example --set dense.backend=torch")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {item!r}: empty key; write section.key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    node: Any = value
    for part in reversed(key.split(".")):
        node = {part: node}
    return node


def read_yaml(path: str | Path) -> dict:
    """Read a YAML mapping, raising :class:`ConfigError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} not found")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {yaml_problem(exc)}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping of sections (frames:, sfm:, ...)")
    return data


def _files_relative_to(data: dict, folder: Path) -> dict:
    """``*_file`` keys of a config file name files relative to that file (as a config written
    next to its data, e.g. the phantom's ``tracker/tracker.yaml``, expects), not to the cwd."""
    out = {}
    for k, v in data.items():
        if isinstance(v, dict):
            v = _files_relative_to(v, folder)
        elif isinstance(v, str) and k.endswith("_file") and v and not Path(v).expanduser().is_absolute():
            v = str(folder / v)
        out[k] = v
    return out


def load_config(path: str | Path | None = None, overrides: Iterable[str] = (), base: dict | None = None) -> Config:
    """Defaults, then ``base`` (a preset), the YAML file at ``path`` (partial is fine; its
    relative ``*_file`` paths are taken from its folder), then ``key=value`` overrides."""
    data: dict = dict(base or {})
    if path is not None:
        data = merge(data, _files_relative_to(read_yaml(path), Path(path).resolve().parent))
    for item in overrides:
        data = merge(data, parse_override(item))
    return from_dict(Config, data)


def apply_overrides(cfg: Config, overrides: Iterable[str]) -> Config:
    """A copy of ``cfg`` with ``key=value`` overrides applied."""
    data = to_dict(cfg)
    for item in overrides:
        data = merge(data, parse_override(item))
    return from_dict(Config, data)


# --------------------------------------------------------------------------- YAML output


def _yaml_scalar(v: Any) -> str:
    text = yaml.safe_dump(v, default_flow_style=True, width=1 << 16).strip()
    return text[:-4].rstrip() if text.endswith("\n...") else text.removesuffix("...").strip()


def dump_yaml(cfg: Any, *, comments: bool = True) -> str:
    """YAML text of a config; with ``comments`` every field's docstring precedes it."""
    lines: list[str] = []

    def emit(obj: Any, indent: int) -> None:
        docs = field_docs(type(obj))
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            pad = "  " * indent
            if comments and f.name in docs:
                for doc_line in docs[f.name].splitlines():
                    lines.append(f"{pad}# {doc_line}".rstrip())
            if dataclasses.is_dataclass(value):
                lines.append(f"{pad}{f.name}:")
                emit(value, indent + 1)
            else:
                lines.append(f"{pad}{f.name}: {_yaml_scalar(to_dict(value) if dataclasses.is_dataclass(value) else (list(value) if isinstance(value, tuple) else value))}")
        if indent == 0:
            lines.append("")

    emit(cfg, 0)
    return "\n".join(lines).rstrip() + "\n"


def defaults_yaml() -> str:
    """The text of ``configs/default.yaml`` (generated from the dataclasses)."""
    header = (
        "# endorecon default configuration (generated by `endorecon config --defaults`; do not edit by hand).\n"
        "# Copy the sections you want to change into your own YAML and pass it with --config FILE,\n"
        "# or override single keys with --set section.key=value.\n\n"
    )
    return header + dump_yaml(Config())


def iter_fields(cls: type = Config, prefix: str = "") -> Iterable[tuple[str, type, str | None]]:
    """All leaf fields as (dotted key, owning dataclass, docstring)."""
    docs = field_docs(cls)
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield key, cls, docs.get(f.name)
            yield from iter_fields(tp, key + ".")
        else:
            yield key, cls, docs.get(f.name)
