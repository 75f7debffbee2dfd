"""Tracker CSV and 4x4 files: round trips, both pose layouts, units, and one-line errors naming the file."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.geometry import random_rotation
from pipeline.nav.tracker_io import read_rigid, read_tracker_csv, rigid_problem, write_tracker_csv


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = random_rotation(rng)
        T[i, :3, 3] = rng.normal(size=3) * 100
    return T


def test_quaternion_csv_round_trip(tmp_path):
    T = _poses(20)
    keys = np.sort(np.random.default_rng(1).uniform(0, 10, 20))
    path = write_tracker_csv(tmp_path / "p.csv", keys, T)
    got = read_tracker_csv(path)
    assert got.key_kind == "time"
    np.testing.assert_allclose(got.keys, keys, atol=1e-6)
    np.testing.assert_allclose(got.T_tracker_from_sensor, T, atol=1e-6)


def test_matrix_csv_in_metres_with_frames(tmp_path):
    T = _poses(5)
    rows = ["# units: m", "frame," + ",".join(f"m{r}{c}" for r in range(4) for c in range(4))]
    for i, M in enumerate(T):
        M = M.copy()
        M[:3, 3] /= 1000.0
        rows.append(f"{i * 3}," + ",".join(f"{v:.12g}" for v in M.reshape(-1)))
    (tmp_path / "m.csv").write_text("\n".join(rows))
    got = read_tracker_csv(tmp_path / "m.csv")
    assert got.key_kind == "frame" and got.units == "m"
    np.testing.assert_array_equal(got.keys, [0, 3, 6, 9, 12])
    np.testing.assert_allclose(got.T_tracker_from_sensor, T, atol=1e-8)


def test_units_from_config_and_separators(tmp_path):
    (tmp_path / "c.csv").write_text("time_ms;x;y;z;qw;qx;qy;qz\n0;1;2;3;1;0;0;0\n500;1.5;2;3;1;0;0;0\n")
    got = read_tracker_csv(tmp_path / "c.csv", units="cm")
    np.testing.assert_allclose(got.keys, [0.0, 0.5])
    np.testing.assert_allclose(got.T_tracker_from_sensor[1, :3, 3], [15, 20, 30])


@pytest.mark.parametrize("text, words", [
    ("time_s,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n1,1,2,3,1,0,0\n", "line 3"),
    ("time_s,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n1,1,2,oops,1,0,0,0\n", "line 3"),
    ("time_s,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n1,1,2,nan,1,0,0,0\n", "NaN"),
    ("time_s,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n1,1,2,3,2,0,0,0\n", "quaternion norm"),
    ("time_s,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n0,1,2,3,1,0,0,0\n", "share"),
    ("t,x,y,z,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n1,1,2,3,1,0,0,0\n", "frame, time_s"),
    ("time_s,x,y,z,rx,ry,rz\n0,1,2,3,1,0,0\n1,1,2,3,1,0,0\n", "qw"),
    ("frame,m00,m01,m02,m03,m10,m11,m12,m13,m20,m21,m22,m23\n0,2,0,0,0,0,2,0,0,0,0,2,0\n1,1,0,0,0,0,1,0,0,0,0,1,0\n",
     "not rigid"),
    ("", "empty"),
])
def test_malformed_csv_is_one_line_naming_the_file(tmp_path, text, words):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError) as exc:
        read_tracker_csv(path)
    msg = str(exc.value)
    assert str(path) in msg and words in msg and "\n" not in msg


def test_rigid_file_reads_and_rejects(tmp_path):
    T = _poses(1)[0]
    (tmp_path / "ok.txt").write_text("# T_sensor_from_camera\n" + "\n".join(" ".join(repr(float(v)) for v in r) for r in T[:3]))
    np.testing.assert_allclose(read_rigid(tmp_path / "ok.txt", "hand-eye"), T, atol=1e-12)
    np.testing.assert_allclose(read_rigid(tmp_path / "ok.txt", "hand-eye", "cm")[:3, 3], T[:3, 3] * 10)
    for name, M, words in (("scaled", np.diag([1.05, 1.05, 1.05, 1.0]), "orthonormal"),
                           ("shear", np.array([[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "orthonormal"),
                           ("mirror", np.diag([-1.0, 1, 1, 1]), "reflection"),
                           ("projective", np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.1, 1.0]]), "last row")):
        path = tmp_path / f"{name}.txt"
        path.write_text("\n".join(" ".join(map(str, r)) for r in M))
        with pytest.raises(InputError) as exc:
            read_rigid(path, "hand-eye")
        assert str(path) in str(exc.value) and words in str(exc.value) and "hand-eye" in str(exc.value)
    (tmp_path / "short.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(InputError, match="4 rows of 4"):
        read_rigid(tmp_path / "short.txt", "hand-eye")
    with pytest.raises(InputError, match="not found"):
        read_rigid(tmp_path / "missing.txt", "hand-eye")


def test_rigid_problem_accepts_float_noise():
    T = _poses(1)[0]
    T[:3, :3] += 1e-6
    assert rigid_problem(T) == ""
