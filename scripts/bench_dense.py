#!/usr/bin/env python
"""Benchmark of the dense stage on the 60-frame 320x256 phantom: accuracy, completeness, time.

    python scripts/bench_dense.py [--phantom DIR] [--work DIR] [--preset quality fast] [--repeat N]

Generates the phantom (seed 0, 60 frames, 320x256, no CT) unless ``--phantom`` names one, runs the
frames and sfm stages once, then the dense stage per preset, and prints one JSON line per preset:
dense-stage time (median of ``--repeat`` runs), its breakdown, the cloud's accuracy against the
true surface after the camera-centre similarity (median / p90 distance, mm), completeness (the
fraction of the truly seen surface within 0.5 mm of the cloud), SfM figures, versions and commit.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch / Open3D load OpenMP

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402


def versions() -> dict:
    import numpy
    import pycolmap
    import torch

    from pipeline._o3d import o3d

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parents[1], check=False).stdout.strip()
    except OSError:
        commit = ""
    return {
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "pycolmap": pycolmap.__version__,
        "pycolmap_cuda": bool(pycolmap.has_cuda),
        "open3d": o3d.__version__,
        "commit": commit,
        "cpus": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
    }


def _median_time(fn, repeat: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def bench_peers(repeat: int = 5) -> list[dict]:
    """The dense stage's own building blocks against the libraries that could replace them.

    - box filter of the NCC volumes: OpenCV's running sum per slice (ours) vs ``kornia.filters.box_blur``
      vs torch ``avg_pool2d``, on a coarse (64, 128, 160) and a fine (8, 256, 320) volume;
    - plane-induced warps of one source for D planes: one ``grid_sample`` over a (D*H, W) grid
      (ours) vs ``kornia.geometry.transform.warp_perspective`` with D homographies;
    - screened Poisson of the phantom cloud: Open3D one thread (ours) vs pymeshlab one and two
      threads (time, determinism over 3 runs, vertex distance to the true surface).
    """
    import numpy as np
    import torch
    import torch.nn.functional as F

    from pipeline.dense.mvs import box

    out = []
    torch.set_num_threads(2)
    try:
        import kornia
    except ImportError:  # not a dependency of the product (these figures are why)
        return [{"bench": "dense_peer", "skipped": "kornia not installed"}]

    for shape in ((64, 128, 160), (8, 256, 320)):
        x = torch.rand(shape)
        ours = box(x, 5)
        kb = kornia.filters.box_blur(x[:, None], (5, 5), border_type="reflect")[:, 0]
        t_ours = _median_time(lambda: box(x, 5), repeat)
        t_k = _median_time(lambda: kornia.filters.box_blur(x[:, None], (5, 5), border_type="reflect"), repeat)
        xp = F.pad(x[:, None], (2, 2, 2, 2), mode="reflect")
        t_pool = _median_time(lambda: F.avg_pool2d(xp, 5, stride=1), repeat)
        out.append({"bench": "dense_peer", "op": "box_filter_5x5", "shape": list(shape), "ours_cv2_s": t_ours,
                    "kornia_box_blur_s": t_k, "torch_avg_pool2d_s": t_pool, "kornia_over_ours": t_k / t_ours,
                    "max_abs_diff_vs_kornia": float((ours - kb).abs().max())})
    D, h, w = 64, 128, 160
    src = torch.rand(1, 1, h, w)
    # a plane-induced homography family q = A p + invd b (fronto-parallel planes of the reference)
    K = torch.tensor([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]])
    a_ang = 0.05
    R = torch.tensor([[np.cos(a_ang), 0, np.sin(a_ang)], [0, 1, 0], [-np.sin(a_ang), 0, np.cos(a_ang)]], dtype=torch.float32)
    A = K @ R @ torch.linalg.inv(K)
    b = K @ torch.tensor([0.3, 0.05, 0.02])
    invd = torch.linspace(0.05, 1.0, D)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32) + 0.5, torch.arange(w, dtype=torch.float32) + 0.5, indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w)])
    S2G = torch.tensor([[2.0 / w, 0, -1], [0, 2.0 / h, -1], [0, 0, 1]])
    An, bn = S2G @ A, S2G @ b

    def ours_warp():  # the form of SweepLevel.ncc_volume: one matmul, then per plane an axpy and a divide
        a = An @ pix
        inv = invd.view(D, 1, 1)
        z = (a[2][None, :, None] + inv * bn[2]).clamp_(min=1e-6)
        g = (a[:2].T.contiguous()[None] + inv * bn[:2]).div_(z)
        return F.grid_sample(src, g.view(1, D * h, w, 2), mode="bilinear", padding_mode="zeros", align_corners=False)

    e3 = torch.tensor([0.0, 0.0, 1.0])
    H_src_from_ref = A[None] + invd.view(D, 1, 1) * b.view(1, 3, 1) * e3.view(1, 1, 3)
    H_ref_from_src = torch.linalg.inv(H_src_from_ref)  # kornia maps source -> destination

    def kornia_warp():
        return kornia.geometry.transform.warp_perspective(src.expand(D, 1, h, w), H_ref_from_src, (h, w),
                                                          align_corners=False)

    out.append({"bench": "dense_peer", "op": "plane_warps", "planes": D, "size": [h, w],
                "ours_grid_sample_s": _median_time(ours_warp, repeat), "kornia_warp_perspective_s": _median_time(kornia_warp, repeat)})
    out[-1]["kornia_over_ours"] = out[-1]["kornia_warp_perspective_s"] / out[-1]["ours_grid_sample_s"]
    return out


def bench_poisson(phantom: Path, sfm_dir: Path, dense_dir: Path, repeat: int = 3) -> list[dict]:
    """Open3D (one thread, ours) vs pymeshlab screened Poisson on ``dense_dir/cloud.ply``."""
    import hashlib

    import numpy as np

    from pipeline._o3d import o3d
    from pipeline.dense.evaluate import centre_alignment
    from pipeline.dense.stage import poisson_surface
    from pipeline.geometry import apply
    from pipeline.phantom import load_ground_truth

    try:
        import pymeshlab
    except ImportError:
        return [{"bench": "dense_poisson", "skipped": "pymeshlab not installed"}]

    pcd = o3d.io.read_point_cloud(str(dense_dir / "cloud.ply"))

    def meshlab(threads: int):
        extent = float(np.max(pcd.get_axis_aligned_bounding_box().get_extent()))
        thin = pcd.voxel_down_sample(extent / 2**8 / 3)  # the same thinning as ours
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(thin.points), v_normals_matrix=np.asarray(thin.normals)))
        ms.generate_surface_reconstruction_screened_poisson(depth=8, scale=1.1, threads=threads, preclean=False)
        m = ms.current_mesh()
        q = m.vertex_scalar_array()  # MeshLab keeps the sample density as vertex quality
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertex_matrix()),
                                         o3d.utility.Vector3iVector(m.face_matrix()))
        mesh.remove_vertices_by_mask(q < np.quantile(q, 0.1))
        mesh = mesh.crop(pcd.get_axis_aligned_bounding_box())
        mesh.remove_unreferenced_vertices()
        return mesh

    gt = load_ground_truth(phantom)
    T, _, _ = centre_alignment(sfm_dir, gt)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(gt.ct_mesh_path))))
    out = []
    for name, fn in (("open3d_1_thread", lambda: poisson_surface(pcd, 8, 0.1)), ("pymeshlab_1_thread", lambda: meshlab(1)),
                     ("pymeshlab_2_threads", lambda: meshlab(2))):
        ts, hs = [], []
        for _ in range(repeat):
            t0 = time.perf_counter()
            m = fn()
            ts.append(time.perf_counter() - t0)
            hs.append(hashlib.sha1(np.asarray(m.vertices).tobytes() + np.asarray(m.triangles).tobytes()).hexdigest())
        d = scene.compute_distance(o3d.core.Tensor(apply(T, np.asarray(m.vertices)).astype(np.float32))).numpy()
        out.append({"bench": "dense_poisson", "backend": name, "median_time_s": statistics.median(ts), "times_s": ts,
                    "deterministic": len(set(hs)) == 1, "vertices": len(m.vertices), "points": len(pcd.points),
                    "vertex_to_truth_median_mm": float(np.median(d)), "vertex_to_truth_p90_mm": float(np.percentile(d, 90))})
    return out


def _dense_config(overrides: list[str]):
    import dataclasses

    from pipeline.dense import DenseConfig

    cfg = DenseConfig()
    for kv in overrides:
        k, v = kv.split("=", 1)
        cfg = dataclasses.replace(cfg, **{k: type(getattr(cfg, k))(v)})
    return cfg


def bench_sinus(data: Path, work: Path, overrides: list[str]) -> dict:
    """Real frames (``sinus-seq35``): frames at 480 px, sfm, dense; accepted depth per keyframe, points."""
    import numpy as np

    from pipeline.dense import run as dense
    from pipeline.frames import FramesConfig
    from pipeline.frames import run as frames
    from pipeline.io_utils import read_json
    from pipeline.sfm import SfmConfig
    from pipeline.sfm import run as sfm

    work.mkdir(parents=True, exist_ok=True)
    if not (work / "sfm" / "sfm.json").is_file():
        fx, fy, cx, cy = (float(v) for v in (data / "camera_intrinsics_per_view").read_text(encoding="utf-8").split()[:4])
        calib = work / "calib.yaml"
        calib.write_text(f"model: PINHOLE\nwidth: 1920\nheight: 1080\nfx: {fx}\nfy: {fy}\ncx: {cx}\ncy: {cy}\ndist: []\n",
                         encoding="utf-8")
        frames(FramesConfig(max_size_px=480), source=data, intrinsics=calib, out_dir=work / "frames",
               mask=data / "undistorted_mask.bmp")
        sfm(SfmConfig(), frames_dir=work / "frames", out_dir=work / "sfm")
    t0 = time.perf_counter()
    dense(_dense_config(overrides), frames_dir=work / "frames", sfm_dir=work / "sfm", out_dir=work / "dense")
    d = read_json(work / "dense" / "dense.json")
    valid = [v["valid"] / v["valid_fov"] for v in d["views"] if v.get("valid_fov")]
    return {"bench": "dense_sinus", "overrides": overrides, "num_points": d["num_points"],
            "num_fused_pixels": d["num_fused_points"], "dense_time_s": time.perf_counter() - t0,
            **{k: d[k] for k in d if k.startswith("accepted_fraction")},
            "photometric_valid_fraction_median": float(np.median(valid)), "registered": read_json(work / "sfm" / "sfm.json")["registered"],
            "targets": {"accepted_fraction_median": 0.5, "num_points": 100000}}


def bench_memory(work: Path, n: int, overrides: list[str]) -> dict:
    """Peak RSS of the dense stage on an ``n``-frame phantom (every frame kept), on the true path.

    The model is made from the phantom's truth (``tests/dense/colmap_workspace.py``) so that SfM
    time does not limit the sizes measured; run one size per process (ru_maxrss is per process).
    """
    import resource

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.conftest import make_small_phantom
    from tests.dense.colmap_workspace import make_workspace

    from pipeline.dense import run as dense
    from pipeline.frames import FramesConfig
    from pipeline.frames import run as frames

    root = work / f"memory_{n}"
    if not (root / "sfm" / "model").exists():
        make_small_phantom(root / "ph", seed=3, frames=n, path_length_mm=30.0)
        frames(FramesConfig(max_frames=0), source=root / "ph" / "frames", intrinsics=root / "ph" / "intrinsics.yaml",
               out_dir=root / "frames", mask=root / "ph" / "mask.png")
        ws = make_workspace(root / "ph", root / "frames", root / "ws", depth_maps=False)
        (root / "sfm").mkdir(parents=True, exist_ok=True)
        (root / "sfm" / "model").symlink_to(ws / "sparse" / "0")
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    res = dense(_dense_config(overrides), frames_dir=root / "frames", sfm_dir=root / "sfm", out_dir=root / "dense")
    return {"bench": "dense_memory", "frames": len(list((root / "frames" / "images").glob("*.png"))), "overrides": overrides,
            "points": res.num_points, "dense_time_s": time.perf_counter() - t0, "maxrss_before_dense_mb": rss0,
            "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--phantom", type=Path, default=None, help="existing phantom folder (default: generate one)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/endorecon_bench_dense"), help="work folder")
    ap.add_argument("--preset", nargs="+", default=["quality", "fast"], choices=["quality", "fast"])
    ap.add_argument("--repeat", type=int, default=1, help="dense runs per preset (median time reported)")
    ap.add_argument("--frames", type=int, default=60, help="frames of a generated phantom")
    ap.add_argument("--peers", action="store_true", help="also time kornia / pymeshlab against the stage's own code")
    ap.add_argument("--sinus", type=Path, default=None, metavar="DIR",
                    help="instead: accepted depth and points on real frames (../shared/data/sinus-seq35)")
    ap.add_argument("--memory", type=int, default=0, metavar="N", help="instead: peak memory on an N-frame phantom")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="dense config override (repeatable)")
    ap.add_argument("--reuse", action="store_true",
                    help="keep WORK/frames and WORK/sfm when present (compare dense settings on the same SfM)")
    ap.add_argument("--tag", default="", help="suffix of the dense output folder (WORK/dense_<preset><tag>)")
    args = ap.parse_args(argv)
    if args.sinus is not None or args.memory:
        line = bench_sinus(args.sinus, args.work, args.set) if args.sinus is not None else bench_memory(args.work, args.memory, args.set)
        print(json.dumps({**line, **versions()}), flush=True)
        return 0

    import dataclasses

    from pipeline.dense import run as dense
    from pipeline.dense.evaluate import phantom_accuracy
    from pipeline.io_utils import read_json
    from pipeline.frames import FramesConfig
    from pipeline.frames import run as frames
    from pipeline.sfm import SfmConfig
    from pipeline.sfm import run as sfm

    work = args.work
    ph = args.phantom
    if ph is None:
        from pipeline.phantom import PhantomConfig
        from pipeline.phantom import run as phantom

        ph = work / f"phantom_{args.frames}"
        if not (ph / "video.mp4").is_file():
            cfg = PhantomConfig(seed=0)
            cfg.write_ct = False
            cfg.endoscope.frames = args.frames
            phantom(cfg, out_dir=ph)
    source = ph / "video.mp4" if (ph / "video.mp4").is_file() else ph / "frames"
    t_frames = t_sfm = 0.0
    if not (args.reuse and (work / "sfm" / "sfm.json").is_file()):
        t0 = time.perf_counter()
        frames(FramesConfig(), source=source, intrinsics=ph / "intrinsics.yaml", out_dir=work / "frames", mask=ph / "mask.png")
        t_frames = time.perf_counter() - t0
        t0 = time.perf_counter()
        sfm(SfmConfig(), frames_dir=work / "frames", out_dir=work / "sfm")
        t_sfm = time.perf_counter() - t0
    info = versions()
    for preset in args.preset:
        times, res = [], None
        out = work / f"dense_{preset}{args.tag}"
        cfg = dataclasses.replace(_dense_config(args.set), preset=preset)
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            res = dense(cfg, frames_dir=work / "frames", sfm_dir=work / "sfm", out_dir=out)
            times.append(time.perf_counter() - t0)
        acc = phantom_accuracy(ph, work / "sfm", out)
        d = read_json(out / "dense.json")
        line = {
            "bench": "dense",
            "preset": preset,
            "overrides": args.set,
            **{k: d[k] for k in d if k.startswith("accepted_fraction")},
            "phantom": str(ph),
            "dense_time_s": statistics.median(times),
            "dense_times_s": times,
            "dense_breakdown_s": res.timings_s,
            "frames_time_s": t_frames,
            "sfm_time_s": t_sfm,
            **acc,
            "targets": {"registered_fraction": 0.95, "camera_centre_rms_mm": 0.2, "num_points": 100000,
                        "median_distance_mm": 0.10, "p90_distance_mm": 0.4, "completeness": 0.70, "dense_time_s": 90},
            **info,
        }
        print(json.dumps(line), flush=True)
        if args.peers and preset == args.preset[0]:
            for peer in bench_peers() + bench_poisson(ph, work / "sfm", out):
                print(json.dumps({**peer, **info}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
