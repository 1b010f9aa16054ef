"""What several commands share: the sub-parser type, error lines, options, and the frame of the commands that
read a PLY cloud (resample, reconstruct)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ingest.ply import PlyCloud
    from service.cli.progress import Progress

    Commands = argparse._SubParsersAction[argparse.ArgumentParser]  # what add_subparsers returns
else:
    Commands = argparse._SubParsersAction


def fail(name: str, message: str, code: int = 1) -> int:
    """Write ``name: message`` on stderr; return the exit code (1: the input or the output, 2: the arguments)."""
    sys.stderr.write(f"{name}: {message}\n")
    return code


def add_merge_options(parser: argparse.ArgumentParser) -> None:
    """--voxel, --no-fidelity and --sigma-mm of scanfuse merge and scanfuse batch merge."""
    parser.add_argument("--voxel", type=float, default=None, help="cell size in metres (default 0.01)")
    parser.add_argument("--no-fidelity", action="store_true", help="merge without fidelity weights")
    parser.add_argument(
        "--sigma-mm", type=float, default=None, help="noise sigma for PLY files without covariances (isotropic)"
    )


def add_cloud_files(parser: argparse.ArgumentParser, *, reads: str, writes: str) -> None:
    """The INPUT and OUTPUT PLY files of scanfuse resample and reconstruct."""
    parser.add_argument("input", type=Path, help=f"PLY cloud to read ({reads})")
    parser.add_argument("output", type=Path, help=writes)


def add_scale_option(parser: argparse.ArgumentParser, meaning: str = "global scale of Eq. 11") -> None:
    """--scale, whose default is SCANFUSE_ANALYSIS__SCALE (1.5)."""
    parser.add_argument("--scale", type=float, default=None, help=f"{meaning} (default 1.5, SCANFUSE_ANALYSIS__SCALE)")


@dataclass(frozen=True)
class CloudInput:
    """The input cloud of scanfuse resample / reconstruct, with the analysis settings and the scale they run with."""

    scale: float  # --scale, else SCANFUSE_ANALYSIS__SCALE
    analysis: dict[str, Any]  # the other SCANFUSE_ANALYSIS__ settings (k, cutoff) as keyword arguments
    cloud: PlyCloud
    start: float  # time.perf_counter() before the file was read
    progress: Progress  # for the computation (closed before the command writes its last line)


def run_on_cloud(
    name: str,
    args: argparse.Namespace,
    *,
    bad_arguments: Callable[[argparse.Namespace], str | None],
    work: Callable[[argparse.Namespace, CloudInput], int],
) -> int:
    """``work(args, input)`` on ``args.input`` read as a PLY cloud, once ``bad_arguments(args)`` found nothing to
    say and the scale is positive; else the exit code, with the message on stderr (2: arguments, 1: the file)."""
    from ingest import IngestError
    from ingest.ply import read_cloud_ply
    from service.cli.progress import Progress
    from service.settings import Settings, analysis_options

    settings = Settings()
    scale = settings.analysis.scale if args.scale is None else args.scale
    problem = bad_arguments(args) or (None if scale > 0 else f"--scale must be positive, got {scale}")
    if problem is not None:
        return fail(name, problem, 2)
    start = time.perf_counter()
    try:
        cloud = read_cloud_ply(args.input)
    except IngestError as exc:
        return fail(name, str(exc))
    with Progress(name) as progress:
        job = CloudInput(scale=scale, analysis=analysis_options(settings), cloud=cloud, start=start, progress=progress)
        return work(args, job)
