"""The cohort manifest: defaults, relative paths, per-case config, and one-line errors."""

from __future__ import annotations

import pytest
import yaml

from pipeline.batch.manifest import load_manifest
from pipeline.config import Config
from pipeline.errors import InputError


def _write(tmp_path, data) -> object:
    p = tmp_path / "cohorts" / "cohort.yaml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return p


def test_defaults_relative_paths_and_overrides(tmp_path):
    m = _write(tmp_path, {
        "defaults": {"intrinsics": "calib.yaml", "mask": "/abs/mask.png", "config": {"dense": {"preset": "fast"}},
                     "set": ["sfm.min_num_matches=20"]},
        "cases": [
            {"name": "p01", "video": "p01/v.mp4", "ct": "p01/ct.nii.gz"},
            {"name": "p02", "frames": "../frames2", "ct": ["a.stl", "b.stl"], "intrinsics": "own.yaml",
             "config": {"dense": {"preset": "quality"}}, "set": "sfm.min_num_matches=30"},
        ],
    })
    c = load_manifest(m, Config(), ["dense.num_threads=1"])
    base = m.parent.resolve()
    p1, p2 = c.cases
    assert p1.source == base / "p01/v.mp4" and p1.intrinsics == base / "calib.yaml" and p1.ct == [base / "p01/ct.nii.gz"]
    assert str(p1.mask) == "/abs/mask.png"
    assert p2.source == base / "../frames2" and p2.intrinsics == base / "own.yaml" and len(p2.ct) == 2
    cfg1, cfg2 = p1.resolved_config(), p2.resolved_config()
    assert cfg1.dense.preset == "fast" and cfg2.dense.preset == "quality"  # the case's own config wins
    assert cfg1.sfm.min_num_matches == 20 and cfg2.sfm.min_num_matches == 30
    assert cfg1.dense.num_threads == 1 and cfg2.dense.num_threads == 1


@pytest.mark.parametrize("data, match", [
    ({"cases": []}, "needs a 'cases:' list"),
    ({"cases": [{"name": "a", "video": "v.mp4", "intrinsics": "c.yaml", "colour": 1}]}, "unknown key 'colour'"),
    ({"cases": [{"name": "a/b", "video": "v.mp4", "intrinsics": "c.yaml"}]}, "must be a folder name"),
    ({"cases": [{"name": "a", "video": "v.mp4", "intrinsics": "c.yaml"}] * 2}, "used twice"),
    ({"cases": [{"name": "a", "video": "v.mp4"}]}, "'intrinsics'"),
    ({"cases": [{"name": "a", "intrinsics": "c.yaml"}]}, "give 'video'"),
    ({"cases": [{"name": "a", "video": "v.mp4", "intrinsics": "c.yaml", "config": {"dense": {"nope": 1}}}]}, "case 'a'"),
    ({"cases": [{"name": "a", "video": "v.mp4", "intrinsics": "c.yaml", "set": ["dense.preset"]}]}, "key=value"),
    ("cases: [name: a\n", "not valid YAML"),
])
def test_manifest_mistakes_are_one_line(tmp_path, data, match):
    m = _write(tmp_path, data)
    with pytest.raises(InputError, match=match) as err:
        load_manifest(m)
    assert "\n" not in str(err.value) and str(m) in str(err.value)


def test_missing_manifest(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_manifest(tmp_path / "nope.yaml")
