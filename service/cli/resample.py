"""``scanfuse resample``: a 3D cloud re-sampled where the confidence says (Sec. 6.1), to fewer or more points."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from service.cli.common import Commands, add_scale_option, fail

NAME = "scanfuse resample"


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "resample", help="re-sample a 3D cloud where the confidence says (Sec. 6.1): fewer or more points"
    )
    parser.add_argument("input", type=Path, help="PLY cloud to read (x y z; other properties kept where known)")
    parser.add_argument("output", type=Path, help="PLY cloud to write (scanfuse's cloud layout)")
    parser.add_argument("--target", type=int, default=None, help="points to end with (below or above the input's)")
    parser.add_argument(
        "--max-variation", type=float, default=None,
        help="error bound on the surface variation lambda_i in (0, 1/3]: remove while no lambda_i rises above it "
        "(or, with --up, insert until none is above it)",
    )  # fmt: skip
    parser.add_argument("--up", action="store_true", help="with --max-variation alone: insert instead of remove")
    add_scale_option(parser)
    parser.set_defaults(func=run)


def _bad_arguments(args: argparse.Namespace, scale: float) -> str | None:
    if args.target is None and args.max_variation is None:
        return "give --target N (points to end with) or --max-variation"
    if args.target is not None and args.target < 1:
        return f"--target must be a positive number of points, got {args.target}"
    if args.max_variation is not None and not 0 < args.max_variation <= 1 / 3:
        return f"--max-variation must lie in (0, 1/3], got {args.max_variation}"
    if not scale > 0:
        return f"--scale must be positive, got {scale}"
    return None


def run(args: argparse.Namespace) -> int:
    from ingest import IngestError
    from ingest.ply import read_cloud_ply
    from service.applications import resample_points, write_resampled_cloud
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
    count = len(cloud)
    sys.stdout.write(f"{NAME}: {args.input} ({count} points) -> {args.output}\n")
    try:
        with Progress(NAME) as progress:
            points, fits = resample_points(
                cloud.points, target=args.target, max_variation=args.max_variation, up=args.up, scale=scale,
                progress=progress.fraction, **analysis_options(settings),
            )  # fmt: skip
    except ValueError as exc:
        return fail(NAME, f"{args.input}: {exc}")
    try:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        write_resampled_cloud(
            args.output,
            source_points=cloud.points,
            covariances=cloud.covariances,
            fidelity=cloud.fidelity,
            count=cloud.count,
            points=points,
            fits=fits,
            comment=f"scanfuse resample of {args.input.name}: confidence = 1 - 3 lambda_i of the re-sampled cloud",
        )
    except OSError as exc:
        return fail(NAME, f"cannot write {args.output}: {exc}")
    sys.stdout.write(
        f"done: {count} -> {len(points)} points, largest lambda {float(fits.variation.max()):.4f}, "
        f"{time.perf_counter() - start:.1f} s -> {args.output.resolve()}\n"
    )
    return 0
