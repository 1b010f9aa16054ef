"""``scanfuse merge``: scans merged into one confidence-weighted cloud (Sec. 6.2)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from service.cli.common import Commands, add_merge_options, fail

NAME = "scanfuse merge"


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser("merge", help="merge scans into one confidence-weighted cloud (Sec. 6.2)")
    parser.add_argument("scans", type=Path, nargs="+", help="recordings, dataset folders or PLY files")
    parser.add_argument("--out", type=Path, required=True, help="merged PLY to write")
    add_merge_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fusion.reconstruction import fuse_scans
    from ingest import IngestError
    from ingest.ply import write_snapshot_ply
    from service.applications import load_scan
    from service.settings import Settings

    settings = Settings()
    voxel = args.voxel if args.voxel is not None else settings.fusion.voxel_size_m
    fidelity = settings.fusion.fidelity and not args.no_fidelity
    start = time.perf_counter()
    scans = []
    try:
        for number, path in enumerate(args.scans, start=1):
            sys.stdout.write(f"  [{number}/{len(args.scans)}] {path}\n")
            sys.stdout.flush()
            scans.append(load_scan(path, voxel=voxel, sigma_mm=args.sigma_mm))
        snapshot = fuse_scans(scans, voxel_size=voxel, fidelity=fidelity)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_snapshot_ply(args.out, snapshot)
    except (IngestError, ValueError) as exc:
        return fail(NAME, str(exc))
    except OSError as exc:
        return fail(NAME, f"cannot write {args.out}: {exc}")
    weighting = "with fidelity weights" if fidelity else "without fidelity weights"
    sys.stdout.write(
        f"done: {len(scans)} scans -> {len(snapshot)} fused points {weighting} in {args.out.resolve()} "
        f"({time.perf_counter() - start:.1f} s)\n"
    )
    return 0
