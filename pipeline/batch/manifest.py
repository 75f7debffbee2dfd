"""The cohort manifest: defaults at the top, then one entry per case.

.. code-block:: yaml

    defaults:                 # any case key except name; a case's own value wins
      intrinsics: calib.yaml
      mask: mask.png
      config: {dense: {preset: fast}}   # config overrides (nested mapping) ...
      set: [register.trim_fraction=0.1] # ... and/or key=value strings
    cases:
      - name: p01_seq1
        video: p01/seq1.mp4   # or frames: p01/seq1_frames/ (a folder of images)
        ct: p01/ct.nii.gz     # optional; a list merges meshes
      - name: p02_seq1
        frames: p02/frames
        colmap: p02/colmap    # optional: start from an existing COLMAP workspace
        config: {sfm: {sequential_overlap: 15}}

Relative paths resolve against the manifest's folder. Mistakes in the manifest itself (unknown
keys, duplicate or unsafe names, bad config keys) refuse the whole batch with one line; a missing
input file fails only its case (recorded in the cohort report).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from pipeline.config import Config, ConfigError, from_dict, iter_fields, merge, parse_override, to_dict
from pipeline.errors import InputError, yaml_problem

#: keys a case (or the defaults) may hold
CASE_KEYS = ("name", "video", "frames", "intrinsics", "ct", "mask", "colmap", "ground_truth", "config", "set")
_PATH_KEYS = ("video", "frames", "intrinsics", "mask", "colmap", "ground_truth")
_THREAD_KEYS = ("run.threads", "sfm.num_threads", "dense.num_threads", "register.threads")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,127}$")


@dataclass
class Case:
    """One case of a cohort: its inputs and its resolved configuration."""

    name: str
    """Folder name of the case under the cohort folder (letters, digits, ``._+-``)."""
    source: Path | None
    """Video file or folder of images (``video`` / ``frames`` in the manifest)."""
    intrinsics: Path | None
    """Calibration YAML."""
    mask: Path | None = None
    """Fixed field-of-view mask image."""
    ct: list[Path] = field(default_factory=list)
    """CT mesh file(s) or a CT volume; empty = no registration."""
    colmap: Path | None = None
    """An existing COLMAP workspace in place of the frames and sfm stages."""
    ground_truth: Path | None = None
    """A phantom folder whose ground truth measures accuracy (phantom cohorts)."""
    config: dict = field(default_factory=dict)
    """The case's whole resolved configuration (``to_dict`` of a :class:`Config`)."""

    def resolved_config(self) -> Config:
        return from_dict(Config, self.config)


@dataclass
class Cohort:
    """A parsed manifest."""

    path: Path
    """The manifest file."""
    cases: list[Case]
    """The cases, in manifest order."""


def _as_path(value: Any, base: Path, where: str, key: str) -> Path:
    if not isinstance(value, (str, Path)) or not str(value).strip():
        raise InputError(f"{where}: '{key}' must be a path, got {value!r}")
    p = Path(str(value)).expanduser()
    return p if p.is_absolute() else (base / p)


def _overrides(value: Any, where: str) -> dict:
    if value is None:
        return {}
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise InputError(f"{where}: 'set' must be a list of 'key=value' strings")
    data: dict = {}
    for item in value:
        try:
            data = merge(data, parse_override(item))
        except ConfigError as exc:
            raise InputError(f"{where}: {exc}") from None
    return data


def _read_manifest(path: Path) -> tuple[dict, dict]:
    """The manifest's YAML and its ``defaults:`` mapping, with the top-level structure checked."""
    if not path.is_file():
        raise InputError(f"cohort manifest {path} not found; give the path of cohort.yaml")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise InputError(f"cohort manifest {path} is not valid YAML: {yaml_problem(exc)}") from None
    if not isinstance(data, dict) or not isinstance(data.get("cases"), list) or not data["cases"]:
        raise InputError(f"cohort manifest {path} needs a 'cases:' list (and optionally 'defaults:'); see docs/batch.md")
    unknown_top = set(data) - {"defaults", "cases"}
    if unknown_top:
        raise InputError(f"cohort manifest {path}: unknown top-level key '{sorted(unknown_top)[0]}' (use defaults: and cases:)")
    defaults = data.get("defaults") or {}
    if not isinstance(defaults, dict):
        raise InputError(f"cohort manifest {path}: 'defaults' must be a mapping")
    if "name" in defaults:
        raise InputError(f"cohort manifest {path}: 'name' cannot be a default (each case names its own folder)")
    return data, defaults


def _case_config(base_data: dict, defaults: dict, entry: dict, extra_overrides: list[str] | None, where: str) -> Config:
    """A case's configuration: the base, then the defaults' and the case's ``config:`` mappings,
    then the defaults', the case's and the batch's ``set:`` overrides."""
    cfg_data = base_data
    for layer in (defaults.get("config"), entry.get("config")):
        if layer is None:
            continue
        if not isinstance(layer, dict):
            raise InputError(f"{where}: 'config' must be a mapping of sections (dense: {{preset: fast}})")
        cfg_data = merge(cfg_data, layer)
    cfg_data = merge(cfg_data, _overrides(defaults.get("set"), where))
    cfg_data = merge(cfg_data, _overrides(entry.get("set"), where))
    cfg_data = merge(cfg_data, _overrides(extra_overrides, where))
    try:
        return from_dict(Config, cfg_data)
    except ConfigError as exc:
        raise InputError(f"{where}: {exc}") from None


def thread_overrides(threads: int) -> list[str]:
    """``key=value`` setting every stage thread key that this version's config has to ``threads``."""
    keys = {k for k, _, _ in iter_fields()}
    return [f"{k}={threads}" for k in _THREAD_KEYS if k in keys]


def load_manifest(path: str | Path, base_config: Config | None = None,
                  extra_overrides: list[str] | None = None) -> Cohort:
    """Parse ``cohort.yaml`` into cases with their resolved configurations.

    Args:
        path: the manifest.
        base_config: configuration under the manifest's (the CLI's ``--config``/``--set``).
        extra_overrides: ``key=value`` applied last to every case (e.g. the batch's stage threads).

    Raises:
        InputError: the manifest is missing, not YAML, or malformed (names the file and the case).
    """
    path = Path(path)
    data, defaults = _read_manifest(path)
    base = path.resolve().parent
    base_data = to_dict(base_config if base_config is not None else Config())
    cases: list[Case] = []
    seen: set[str] = set()
    for i, entry in enumerate(data["cases"]):
        where = f"cohort manifest {path}, case {i + 1}"
        if not isinstance(entry, dict):
            raise InputError(f"{where}: each case is a mapping with at least 'name'")
        bad = [k for k in (*defaults, *entry) if k not in CASE_KEYS]
        if bad:
            raise InputError(f"{where}: unknown key '{bad[0]}'; case keys are {', '.join(CASE_KEYS)}")
        name = entry.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise InputError(f"{where}: 'name' {name!r} must be a folder name (letters, digits, '._+-')")
        where = f"cohort manifest {path}, case '{name}'"
        if name in seen:
            raise InputError(f"{where}: the name is used twice; each case needs its own folder")
        seen.add(name)
        merged = {**defaults, **entry}
        if "video" in entry and "frames" in entry:
            raise InputError(f"{where}: give 'video' or 'frames', not both")
        if ("video" in entry or "frames" in entry) and ("video" in defaults or "frames" in defaults):
            merged.pop("frames" if "video" in entry else "video", None)
        src_key = "video" if "video" in merged else "frames" if "frames" in merged else None
        paths = {k: _as_path(merged[k], base, where, k) for k in _PATH_KEYS if merged.get(k) is not None}
        if src_key is None and "colmap" not in paths:
            raise InputError(f"{where}: give 'video' (a file) or 'frames' (a folder of images), or 'colmap'")
        if src_key is not None and "intrinsics" not in paths:
            raise InputError(f"{where}: 'intrinsics' (calibration YAML) is missing, in the case or in defaults")
        ct = merged.get("ct") or []
        ct_list = [ct] if isinstance(ct, (str, Path)) else ct
        if not isinstance(ct_list, list):
            raise InputError(f"{where}: 'ct' must be a path or a list of paths")
        cfg = _case_config(base_data, defaults, entry, extra_overrides, where)
        cases.append(Case(
            name=name,
            source=paths.get(src_key) if src_key else None,
            intrinsics=paths.get("intrinsics"),
            mask=paths.get("mask"),
            ct=[_as_path(c, base, where, "ct") for c in ct_list],
            colmap=paths.get("colmap"),
            ground_truth=paths.get("ground_truth"),
            config=to_dict(cfg),
        ))
    return Cohort(path=path, cases=cases)


def case_inputs(case: Case):
    """The orchestrator's :class:`pipeline.orchestrate.Inputs` of a case."""
    from pipeline.orchestrate import Inputs

    kw: dict[str, Any] = dict(source=case.source, intrinsics=case.intrinsics, mask=case.mask, ct=list(case.ct),
                              ground_truth=case.ground_truth)
    if case.colmap is not None:
        if "colmap" not in {f.name for f in dataclasses.fields(Inputs)}:
            raise InputError(f"case '{case.name}': this version of endorecon cannot start from a COLMAP workspace")
        kw["colmap"] = case.colmap
    return Inputs(**kw)
