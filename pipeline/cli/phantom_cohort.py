"""``endorecon phantom-cohort``: a cohort of varied phantom cases and its manifest, for tests and benchmarks."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.common import size_arg

HELP = "make a cohort of phantom cases (varied seeds, anatomies, appearance) and its cohort.yaml"

_size = size_arg(32, "160x128")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from pipeline.batch.phantoms import PhantomCohortOptions as O

    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="cohort folder (receives case_XX/ and cohort.yaml)")
    p.add_argument("--cases", type=int, default=O.cases, help=f"number of cases (default {O.cases})")
    p.add_argument("--frames", type=int, default=O.frames, help=f"frames per case (default {O.frames})")
    p.add_argument("--size", type=_size, default=(O.width, O.height), metavar="WxH",
                   help=f"image size (default {O.width}x{O.height})")
    p.add_argument("--path-length", type=float, default=O.path_length_mm, metavar="MM",
                   help=f"camera travel per case, mm (default {O.path_length_mm:g})")
    p.add_argument("--ct", choices=("volume", "mesh", "none"), default=O.ct,
                   help="CT of each case: a volume to segment (default), the mesh, or none")
    p.add_argument("--seed", type=int, default=O.seed, help="seed of the first case (case k: seed + k)")


def main(args: argparse.Namespace, cfg) -> int:
    from pipeline.batch.phantoms import PhantomCohortOptions, make_phantom_cohort
    from pipeline.log import get_logger

    opts = PhantomCohortOptions(cases=args.cases, frames=args.frames, width=args.size[0], height=args.size[1],
                                path_length_mm=args.path_length, ct=args.ct, seed=args.seed)
    if opts.frames < 2:
        from pipeline.errors import InputError

        raise InputError("--frames must be at least 2")
    manifest = make_phantom_cohort(args.out, opts)
    get_logger(__name__).info("wrote %d cases and %s; run: endorecon batch %s --out runs/%s",
                              opts.cases, manifest, manifest, Path(args.out).name)
    return 0
