"""``scanfuse reconstruct``: a watertight triangle mesh from a 3D cloud by geodesic active contours (Sec. 6.3)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from service.cli.common import Commands, add_scale_option, fail

NAME = "scanfuse reconstruct"


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "reconstruct", help="watertight triangle mesh from a 3D cloud by geodesic active contours (Sec. 6.3)"
    )
    parser.add_argument("input", type=Path, help="PLY cloud to read (x y z)")
    parser.add_argument("output", type=Path, help="PLY mesh to write (vertices and triangles)")
    parser.add_argument("--resolution", type=int, default=128, help="grid cells along the longest side")
    add_scale_option(parser, "kernel width in voxels, Eq. 11")
    parser.add_argument("--iterations", type=int, default=300, help="at most this many level-set steps")
    parser.set_defaults(func=run)


def _bad_arguments(args: argparse.Namespace, scale: float) -> str | None:
    if args.resolution < 8 or args.resolution > 1024:
        return f"--resolution must lie in 8..1024, got {args.resolution}"
    if not scale > 0:
        return f"--scale must be positive, got {scale}"
    if args.iterations < 1:
        return f"--iterations must be positive, got {args.iterations}"
    return None


def run(args: argparse.Namespace) -> int:
    from ingest import IngestError
    from ingest.ply import read_cloud_ply
    from service.applications import reconstruct_points
    from service.cli.progress import Progress
    from service.settings import Settings, analysis_options

    settings = Settings()
    scale = settings.analysis.scale if args.scale is None else args.scale
    problem = _bad_arguments(args, scale)
    if problem is not None:
        return fail(NAME, problem, 2)
    start = time.perf_counter()
    try:
        cloud = read_cloud_ply(args.input)
    except IngestError as exc:
        return fail(NAME, str(exc))
    sys.stdout.write(f"{NAME}: {args.input} ({len(cloud)} points) -> {args.output}, {args.resolution} cells\n")
    try:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        with Progress(NAME) as progress:
            mesh = reconstruct_points(
                cloud.points, args.output, resolution=args.resolution, scale=scale, iterations=args.iterations,
                progress=progress.fraction, comment=f"scanfuse reconstruct of {args.input.name}",
                **analysis_options(settings),
            )  # fmt: skip
    except ValueError as exc:
        return fail(NAME, f"{args.input}: {exc}")
    except OSError as exc:
        return fail(NAME, f"cannot write {args.output}: {exc}")
    sys.stdout.write(
        f"done: {mesh['vertices']} vertices, {mesh['triangles']} triangles, watertight, "
        f"{time.perf_counter() - start:.1f} s -> {args.output.resolve()}\n"
    )
    return 0
