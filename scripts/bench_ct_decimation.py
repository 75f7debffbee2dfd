"""Quadric decimation of CT meshes: Open3D (the ct stage's, ``pipeline.mesh_utils.decimate``) vs
MeshLab's quadric edge collapse (pymeshlab), in the same process.

Meshes: the ct stage's mesh of the phantom CT volume (0.5 mm voxels, marching cubes, cleaned) and,
when ``../shared/data/upper-airway-pd01`` is present, the real upper-airway CT mesh (mm). Each is
decimated to 25 % and 10 % of its triangles. Per row: median time of ``--repeats`` runs, whether
the runs gave identical meshes, triangles reached, the surface deviation both ways (original
vertices to the decimated mesh: mean / p99 / max; decimated vertices to the original: max, mm),
non-manifold and boundary edges, and the fraction of decimated faces whose normal opposes the
original surface's (they would flip the error map's sign there).

Usage::

    OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/bench_ct_decimation.py --out benchmarks/ct_decimation

Writes ``<out>.json`` (rows plus a ``meta`` line) and ``<out>.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.mesh_utils import decimate  # noqa: E402
from pipeline.spatial import CovarianceTree  # noqa: E402

DATA = REPO / ".." / "shared" / "data"


def phantom_ct_mesh() -> tuple[np.ndarray, np.ndarray]:
    from pipeline.ct.config import CtConfig
    from pipeline.ct.stage import run as ct_stage
    from pipeline.io.ply import read_ply
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import AirwayConfig, CtVolumeConfig
    from pipeline.phantom.ct_volume import make_ct

    with tempfile.TemporaryDirectory() as d:
        airway = make_airway(AirwayConfig(), 0)
        make_ct(airway, CtVolumeConfig(voxel_mm=0.5), 0).save(Path(d) / "ct.nii.gz")
        ply = read_ply(ct_stage(CtConfig(), source=Path(d) / "ct.nii.gz", out_dir=Path(d) / "ct").mesh)
    return ply.vertices, ply.faces


def real_airway_mesh() -> tuple[np.ndarray, np.ndarray] | None:
    from pipeline.ct.clean import clean_mesh
    from pipeline.spatial.meshes import load_upper_airway_mm

    if not (DATA / "upper-airway-pd01").exists():
        return None
    V, F = load_upper_airway_mm(DATA)
    V, F, _ = clean_mesh(V, F, name="upper airway")
    return V, F


def open3d_decimate(V, F, target):
    v, f, _ = decimate(V, F, target)
    return v, f


def meshlab_decimate(V, F, target, **options):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target), **options)
    ms.meshing_remove_unreferenced_vertices()
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), np.float64), np.asarray(m.face_matrix(), np.int64)


PEERS = {
    "open3d (ours)": open3d_decimate,
    "meshlab defaults": meshlab_decimate,
    "meshlab preserve normal+topology+boundary": lambda V, F, t: meshlab_decimate(
        V, F, t, preservenormal=True, preservetopology=True, preserveboundary=True),
}


def edge_counts(F: np.ndarray) -> tuple[int, int]:
    edges = np.sort(np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int((counts > 2).sum()), int((counts == 1).sum())


def face_normals(V, F):
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def quality(V, F, v, f) -> dict:
    orig = CovarianceTree(V, F)
    dec = CovarianceTree(v, f)
    d_to_dec = np.asarray(dec.closest_points(V).distances)
    q = orig.closest_points(v[f].mean(axis=1))
    opposed = float(np.mean(np.sum(face_normals(v, f) * face_normals(V, F)[np.asarray(q.faces)], axis=1) < 0))
    nonmanifold, boundary = edge_counts(f)
    return {
        "orig_to_dec_mean_mm": float(d_to_dec.mean()),
        "orig_to_dec_p99_mm": float(np.quantile(d_to_dec, 0.99)),
        "orig_to_dec_max_mm": float(d_to_dec.max()),
        "dec_to_orig_max_mm": float(np.asarray(orig.closest_points(v).distances).max()),
        "nonmanifold_edges": nonmanifold,
        "boundary_edges": boundary,
        "opposed_normal_fraction": opposed,
    }


def bench(name: str, V: np.ndarray, F: np.ndarray, repeats: int) -> list[dict]:
    rows = []
    _, boundary0 = edge_counts(F)
    for frac in (0.25, 0.10):
        target = int(len(F) * frac)
        for peer, fn in PEERS.items():
            times, outs = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                v, f = fn(V, F, target)
                times.append(time.perf_counter() - t0)
                outs.append((v.tobytes(), f.tobytes()))
            row = {"bench": "ct_decimation", "mesh": name, "faces_in": int(len(F)), "boundary_edges_in": boundary0,
                   "target_fraction": frac, "peer": peer, "median_s": float(np.median(times)),
                   "deterministic": all(o == outs[0] for o in outs), "faces_out": int(len(f)), **quality(V, F, v, f)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def meta() -> dict:
    import pymeshlab

    from pipeline._o3d import o3d

    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    try:
        pml = pymeshlab.__version__
    except AttributeError:
        from importlib.metadata import version

        pml = version("pymeshlab")
    return {"meta": True, "commit": commit, "open3d": o3d.__version__, "pymeshlab": pml,
            "python": platform.python_version(), "cpus": os.cpu_count(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "load_average_1min": os.getloadavg()[0],
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def markdown(rows: list[dict], info: dict, command: str) -> str:
    lines = [
        "# Quadric decimation of CT meshes: Open3D (ours) vs MeshLab",
        "",
        f"Command: `{command}`",
        "",
        f"Commit {info['commit'][:10]}, Open3D {info['open3d']}, pymeshlab {info['pymeshlab']}, {info['cpus']} CPUs, "
        f"OMP_NUM_THREADS={info['omp_num_threads']}, load {info['load_average_1min']:.1f}, {info['date_utc']}.",
        "Deviation: original vertices to the decimated mesh (mean / p99 / max) and decimated vertices to the "
        "original (max), mm; 'opposed': decimated faces whose normal opposes the original surface's.",
        "",
        "| mesh | faces in → target | peer | median time | deterministic | faces out | orig→dec mean / p99 / max | dec→orig max | non-manifold / boundary edges (in) | opposed |",
        "|---|---|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['mesh']} | {r['faces_in']:,} → {100 * r['target_fraction']:.0f} % | {r['peer']} | {r['median_s']:.2f} s | "
            f"{'yes' if r['deterministic'] else '**no**'} | {r['faces_out']:,} | {r['orig_to_dec_mean_mm']:.3f} / "
            f"{r['orig_to_dec_p99_mm']:.3f} / {r['orig_to_dec_max_mm']:.3f} | {r['dec_to_orig_max_mm']:.3f} | "
            f"{r['nonmanifold_edges']} / {r['boundary_edges']} ({r['boundary_edges_in']}) | "
            f"{100 * r['opposed_normal_fraction']:.2f} % |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output prefix (writes .json and .md)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per peer (median time, determinism)")
    args = ap.parse_args()
    meshes = {"phantom CT (ct stage, 0.5 mm voxels)": phantom_ct_mesh()}
    real = real_airway_mesh()
    if real is not None:
        meshes["real upper airway (pd01)"] = real
    rows = []
    for name, (V, F) in meshes.items():
        rows += bench(name, V, F, args.repeats)
    info = meta()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text("\n".join(json.dumps(r) for r in [*rows, info]) + "\n")
    command = "OMP_NUM_THREADS=2 nice -n 10 .venv/bin/python scripts/bench_ct_decimation.py --out " + str(args.out)
    args.out.with_suffix(".md").write_text(markdown(rows, info, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
