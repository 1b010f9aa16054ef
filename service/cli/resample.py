"""``scanfuse resample``: a 3D cloud re-sampled where the confidence says (Sec. 6.1), to fewer or more points."""

from __future__ import annotations

import argparse
import sys
import time

from service.cli.common import CloudInput, Commands, add_cloud_files, add_scale_option, fail, run_on_cloud

NAME = "scanfuse resample"


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "resample", help="re-sample a 3D cloud where the confidence says (Sec. 6.1): fewer or more points"
    )
    add_cloud_files(
        parser, reads="x y z; other properties kept where known", writes="PLY cloud to write (scanfuse's cloud layout)"
    )
    parser.add_argument("--target", type=int, default=None, help="points to end with (below or above the input's)")
    parser.add_argument(
        "--max-variation", type=float, default=None,
        help="error bound on the surface variation lambda_i in (0, 1/3]: remove while no lambda_i rises above it "
        "(or, with --up, insert until none is above it)",
    )  # fmt: skip
    parser.add_argument("--up", action="store_true", help="with --max-variation alone: insert instead of remove")
    add_scale_option(parser)
    parser.set_defaults(func=run)


def _bad_arguments(args: argparse.Namespace) -> str | None:
    if args.target is None and args.max_variation is None:
        return "give --target N (points to end with) or --max-variation"
    if args.target is not None and args.target < 1:
        return f"--target must be a positive number of points, got {args.target}"
    if args.max_variation is not None and not 0 < args.max_variation <= 1 / 3:
        return f"--max-variation must lie in (0, 1/3], got {args.max_variation}"
    return None


def run(args: argparse.Namespace) -> int:
    return run_on_cloud(NAME, args, bad_arguments=_bad_arguments, work=_resample)


def _resample(args: argparse.Namespace, job: CloudInput) -> int:
    from service.applications import resample_points, write_resampled_cloud

    cloud, scale, start = job.cloud, job.scale, job.start
    count = len(cloud)
    sys.stdout.write(f"{NAME}: {args.input} ({count} points) -> {args.output}\n")
    try:
        points, fits = resample_points(
            cloud.points, target=args.target, max_variation=args.max_variation, up=args.up, scale=scale,
            progress=job.progress.fraction, **job.analysis,
        )  # fmt: skip
    except ValueError as exc:
        return fail(NAME, f"{args.input}: {exc}")
    finally:
        job.progress.close()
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
