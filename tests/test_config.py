"""Configuration: defaults, YAML files, overrides, bad keys and types, docs, default.yaml sync."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from pipeline.config import (
    DEFAULTS_YAML,
    Config,
    apply_overrides,
    defaults_yaml,
    dump_yaml,
    from_dict,
    iter_fields,
    load_config,
    parse_override,
    to_dict,
)
from pipeline.errors import ConfigError


def test_defaults_equal_dataclass_defaults():
    assert load_config() == Config()


def test_default_yaml_in_sync_with_dataclasses():
    assert DEFAULTS_YAML.read_text(encoding="utf-8") == defaults_yaml(), "regenerate with: endorecon config --defaults > configs/default.yaml"


def test_default_yaml_loads_to_defaults():
    assert load_config(DEFAULTS_YAML) == Config()


def test_every_field_has_a_docstring():
    missing = [key for key, _cls, doc in iter_fields() if not doc]
    assert not missing, f"fields without a docstring: {missing}"


def test_yaml_file_partial_and_overrides_win(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("register:\n  max_iterations: 7\nphantom:\n  seed: 3\n")
    cfg = load_config(p, ["phantom.seed=11"])
    assert cfg.register.max_iterations == 7
    assert cfg.phantom.seed == 11
    assert cfg.dense == Config().dense  # untouched sections keep defaults


def test_override_parses_yaml_values():
    assert parse_override("a.b=1.5") == {"a": {"b": 1.5}}
    assert parse_override("a=[1, 2]") == {"a": [1, 2]}
    assert parse_override("a=true") == {"a": True}
    assert parse_override("a=text") == {"a": "text"}


@pytest.mark.parametrize("item", ["nokey", "=3", "a..b=1"])
def test_malformed_override(item):
    with pytest.raises(ConfigError):
        parse_override(item)


def test_unknown_key_names_the_key():
    with pytest.raises(ConfigError, match=r"register\.bogus"):
        load_config(overrides=["register.bogus=1"])
    with pytest.raises(ConfigError, match=r"'nosuchsection'"):
        load_config(overrides=["nosuchsection.x=1"])


@pytest.mark.parametrize(
    "item, key",
    [
        ("phantom.seed=abc", "phantom.seed"),
        ("phantom.seed=1.5", "phantom.seed"),
        ("phantom.seed=true", "phantom.seed"),
        ("phantom=3", "phantom"),
    ],
)
def test_wrong_type_names_the_key(item, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(overrides=[item])


def test_int_accepted_for_float_fields():
    float_fields = [
        (k, c) for k, c, _ in iter_fields() if c is not Config and any(
            f.name == k.split(".")[-1] and f.type in (float, "float") for f in dataclasses.fields(c))
    ]
    assert float_fields, "expected some float fields"
    key = float_fields[0][0]
    cfg = load_config(overrides=[f"{key}=2"])
    section, *rest = key.split(".")
    value = getattr(getattr(cfg, section), rest[0]) if len(rest) == 1 else None
    if value is not None:
        assert isinstance(value, float) and value == 2.0


def test_bad_yaml_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("register: [unclosed\n")
    with pytest.raises(ConfigError, match="bad.yaml"):
        load_config(p)
    p.write_text("- a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")


def test_dump_round_trip():
    cfg = apply_overrides(Config(), ["phantom.seed=5", "register.max_iterations=9"])
    back = from_dict(Config, yaml.safe_load(dump_yaml(cfg)))
    assert back == cfg
    assert to_dict(back) == to_dict(cfg)
