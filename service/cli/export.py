"""``scanfuse export``: a session folder or a recording as an MCAP file with Foxglove's well-known schemas
(see :mod:`service.export`); Foxglove (and Rerun) open it."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli.common import Commands, fail

NAME = "scanfuse export"
SOURCE = "a session folder (<data_dir>/sessions/<id>), or a recording folder or .tar"
VOXEL = "cell size of the fused cloud in metres (default 0.01, SCANFUSE_FUSION__VOXEL_SIZE_M)"


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "export", help="write a session folder or a recording as an MCAP file with Foxglove's schemas"
    )
    parser.add_argument("source", type=Path, help=SOURCE)
    parser.add_argument("out", type=Path, help="MCAP file to write (OUT.mcap)")
    parser.add_argument("--voxel-size", type=float, default=None, help=VOXEL)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ingest import IngestError
    from service.cli.progress import Progress
    from service.export import export_foxglove
    from service.settings import Settings

    voxel = args.voxel_size if args.voxel_size is not None else Settings().fusion.voxel_size_m
    if not voxel > 0:
        return fail(NAME, f"--voxel-size must be positive, got {voxel}", 2)
    if not args.source.exists():
        return fail(NAME, f"{args.source}: no such session or recording")
    sys.stdout.write(f"{NAME}: {args.source} -> {args.out}\n")
    try:
        with Progress(NAME) as progress:
            summary = export_foxglove(args.source, args.out, voxel_size_m=voxel, progress=progress.count)
    except (IngestError, ValueError) as exc:
        return fail(NAME, str(exc))
    except OSError as exc:
        return fail(NAME, f"cannot write {args.out}: {exc}")
    sys.stdout.write(json.dumps(summary, indent=2, default=str) + "\n")
    return 0
