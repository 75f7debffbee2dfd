"""``endorecon reconstruct`` end to end on a tiny phantom, and its one-line errors."""

from __future__ import annotations

import json

from pipeline.cli import main
from tests.conftest import make_small_phantom


def test_reconstruct_command_writes_all_three_stages(tmp_path):
    ph = make_small_phantom(tmp_path / "ph", seed=2, frames=12, path_length_mm=6.0, size=(160, 128), video=True)
    out = tmp_path / "run"
    rc = main(["-q", "reconstruct", str(ph / "video.mp4"), "--intrinsics", str(ph / "intrinsics.yaml"),
               "--mask", str(ph / "mask.png"), "--out", str(out), "--fast", "--set", "dense.poisson_depth=6"])
    assert rc == 0
    assert len(list((out / "frames" / "images").glob("*.png"))) == 12
    cams = json.loads((out / "sfm" / "cameras.json").read_text(encoding="utf-8"))
    assert cams["registered"] >= 11
    info = json.loads((out / "dense" / "dense.json").read_text(encoding="utf-8"))
    assert info["num_points"] > 1000 and info["config"]["preset"] == "fast" and info["config"]["poisson_depth"] == 6
    assert (out / "dense" / "cloud.ply").stat().st_size > 0 and (out / "dense" / "surface.ply").is_file()


def test_reconstruct_errors_are_one_line(tmp_path, capsys):
    src = tmp_path / "frames"
    src.mkdir()
    rc = main(["reconstruct", str(src), "--intrinsics", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.yaml" in err[0] and "--intrinsics" in err[0]
