"""``scanfuse reconstruct``: a watertight triangle mesh from a 3D cloud by geodesic active contours (Sec. 6.3)."""

from __future__ import annotations

import argparse
import sys
import time

from service.cli.common import CloudInput, Commands, add_cloud_files, add_scale_option, fail, run_on_cloud

NAME = "scanfuse reconstruct"


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "reconstruct", help="watertight triangle mesh from a 3D cloud by geodesic active contours (Sec. 6.3)"
    )
    add_cloud_files(parser, reads="x y z", writes="PLY mesh to write (vertices and triangles)")
    parser.add_argument("--resolution", type=int, default=128, help="grid cells along the longest side")
    add_scale_option(parser, "kernel width in voxels, Eq. 11")
    parser.add_argument("--iterations", type=int, default=300, help="at most this many level-set steps")
    parser.set_defaults(func=run)


def _bad_arguments(args: argparse.Namespace) -> str | None:
    if args.resolution < 8 or args.resolution > 1024:
        return f"--resolution must lie in 8..1024, got {args.resolution}"
    if args.iterations < 1:
        return f"--iterations must be positive, got {args.iterations}"
    return None


def run(args: argparse.Namespace) -> int:
    return run_on_cloud(NAME, args, bad_arguments=_bad_arguments, work=_reconstruct)


def _reconstruct(args: argparse.Namespace, job: CloudInput) -> int:
    from service.applications import reconstruct_points

    sys.stdout.write(f"{NAME}: {args.input} ({len(job.cloud)} points) -> {args.output}, {args.resolution} cells\n")
    try:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        mesh = reconstruct_points(
            job.cloud.points, args.output, resolution=args.resolution, scale=job.scale, iterations=args.iterations,
            progress=job.progress.fraction, comment=f"scanfuse reconstruct of {args.input.name}", **job.analysis,
        )  # fmt: skip
    except ValueError as exc:
        return fail(NAME, f"{args.input}: {exc}")
    except OSError as exc:
        return fail(NAME, f"cannot write {args.output}: {exc}")
    finally:
        job.progress.close()
    sys.stdout.write(
        f"done: {mesh['vertices']} vertices, {mesh['triangles']} triangles, watertight, "
        f"{time.perf_counter() - job.start:.1f} s -> {args.output.resolve()}\n"
    )
    return 0
