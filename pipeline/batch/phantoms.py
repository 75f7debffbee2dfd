"""A cohort of phantom cases (varied seeds, anatomies and appearance) with its ``cohort.yaml``.

Each case is a full phantom folder (video, intrinsics, mask, CT, ground truth) from
:func:`pipeline.phantom.run`, its airway and look drawn from a seeded generator so that the cases
differ as patients do: bend, calibre, cross-section, a bifurcation or not, mucosa colour and
texture strength, highlights, noise and light.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from pipeline.config import from_dict, merge, to_dict
from pipeline.errors import InputError
from pipeline.io_utils import write_text
from pipeline.log import get_logger

log = get_logger(__name__)


@dataclass
class PhantomCohortOptions:
    """What the phantom cohort looks like."""

    cases: int = 4
    """Number of cases."""
    frames: int = 24
    """Frames per case."""
    width: int = 160
    """Image width, px."""
    height: int = 128
    """Image height, px."""
    path_length_mm: float = 20.0
    """Camera travel per case, mm."""
    ct: str = "volume"
    """CT input of each case: 'volume' (ct.nii.gz, segmented by the ct stage), 'mesh' (ct_mesh.ply) or 'none'."""
    seed: int = 0
    """Seed of the first case; case k uses seed + k (anatomy, appearance and noise)."""


def case_overrides(k: int, opts: PhantomCohortOptions) -> dict:
    """Phantom config overrides of case ``k``: drawn from a generator seeded with ``seed + k``."""
    rng = np.random.default_rng(opts.seed + k)
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    base_rgb = np.clip(np.array([0.75, 0.24, 0.17]) * rng.uniform(0.85, 1.15, 3), 0.05, 0.95)
    return {
        "seed": opts.seed + k,
        "airway": {
            "bifurcation": bool(k % 2 == 1),
            "bend_mm": u(10.0, 35.0),
            "entry_radius_mm": u(8.0, 10.0),
            "deep_radius_mm": u(5.0, 7.0),
            "ellipticity": u(0.1, 0.3),
            "bump_amplitude": u(0.04, 0.12),
            "radius_variation": u(0.1, 0.22),
            "target_triangles": 30_000,
        },
        "path": {"start_mm": u(8.0, 14.0), "length_mm": opts.path_length_mm},
        "endoscope": {
            "frames": opts.frames, "width": opts.width, "height": opts.height,
            "specular": u(0.15, 0.35), "noise_sigma": u(0.005, 0.015), "light_power": u(0.8, 1.2),
        },
        "texture": {
            "base_rgb": [round(float(v), 3) for v in base_rgb],
            "blotch_strength": u(0.25, 0.45), "detail_strength": u(0.2, 0.35), "vessel_strength": u(0.3, 0.55),
        },
        "write_ct": opts.ct == "volume",
    }


def make_phantom_cohort(out_dir: str | Path, opts: PhantomCohortOptions) -> Path:
    """Write ``out_dir/case_XX/`` phantoms and ``out_dir/cohort.yaml``; returns the manifest path.

    A case folder whose phantom is already complete with the same parameters is kept (rerun = resume).
    """
    from pipeline.phantom import PhantomConfig
    from pipeline.phantom import run as make_phantom

    if opts.cases < 1:
        raise InputError("--cases must be at least 1")
    if opts.ct not in ("volume", "mesh", "none"):
        raise InputError(f"--ct {opts.ct!r}: use volume, mesh or none")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cases = []
    for k in range(opts.cases):
        name = f"case_{k:02d}"
        over = case_overrides(k, opts)
        cfg = from_dict(PhantomConfig, merge(to_dict(PhantomConfig()), over))
        folder = out / name
        stamp = folder / "cohort_params.yaml"
        wanted = yaml.safe_dump(to_dict(cfg), sort_keys=True)
        done = (folder / "phantom.json").exists() and stamp.exists() and stamp.read_text(encoding="utf-8") == wanted
        if not done:
            log.info("phantom cohort: %s (seed %d, %s)", name, cfg.seed, "bifurcation" if cfg.airway.bifurcation else "tube")
            make_phantom(cfg, out_dir=folder)
            write_text(stamp, wanted)
        entry = {"name": name, "video": f"{name}/video.mp4", "intrinsics": f"{name}/intrinsics.yaml",
                 "mask": f"{name}/mask.png", "ground_truth": name}
        if opts.ct == "volume":
            entry["ct"] = f"{name}/ct.nii.gz"
        elif opts.ct == "mesh":
            entry["ct"] = f"{name}/ct_mesh.ply"
        cases.append(entry)
    manifest = out / "cohort.yaml"
    header = (f"# phantom cohort: {opts.cases} cases, {opts.frames} frames of {opts.width}x{opts.height}, "
              f"seeds {opts.seed}..{opts.seed + opts.cases - 1}\n"
              f"# run it with: endorecon batch {manifest} --out runs/{out.name}\n")
    write_text(manifest, header + yaml.safe_dump({"defaults": {}, "cases": cases}, sort_keys=False))
    return manifest
