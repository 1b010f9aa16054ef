"""``scanfuse inspect``: a source read frame by frame, with each frame's points, dropped pixels and noise."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from service.cli.common import Commands, fail

if TYPE_CHECKING:
    from ingest import PointSet

HEADER = "   seq     time s   points  dropped  largest sigma mm: median, max  smallest: median\n"


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "inspect", help="read a source frame by frame and report points, dropped pixels and noise sigmas"
    )
    parser.add_argument(
        "--source", default=None, help="oak, recording, dataset or synthetic ($SCANFUSE_INGEST__SOURCE)"
    )
    parser.add_argument("--path", type=Path, default=None, help="recording or dataset (default: the shipped recording)")
    parser.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ingest import IngestError, frame_to_points, open_source
    from service.settings import Settings, points_options, source_options

    settings = Settings()
    overrides = {k: v for k, v in (("source", args.source), ("path", args.path)) if v is not None}
    if overrides:
        settings = settings.model_copy(update={"ingest": settings.ingest.model_copy(update=overrides)})
    count = total_points = 0
    try:
        kind, options = source_options(settings)
        point_options = points_options(settings)
        frames = open_source(kind, **options)
        sys.stdout.write(f"scanfuse inspect: {kind} {options.get('path', '')}\n")
        sys.stdout.write(HEADER)
        for frame in frames:
            cloud = frame_to_points(frame, **point_options)
            sys.stdout.write(frame_row(cloud))
            count += 1
            total_points += len(cloud)
            if args.frames is not None and count >= args.frames:
                break
    except (IngestError, ValueError) as exc:
        return fail("scanfuse inspect", str(exc))
    sys.stdout.write(f"done: {count} frames, {total_points} points\n")
    return 0


def frame_row(cloud: PointSet) -> str:
    """One row of the table: seq, time, points, dropped pixels and the noise sigmas (mm) of a frame's points."""
    import numpy as np

    if len(cloud):
        sigma = np.sqrt(np.maximum(np.linalg.eigvalsh(cloud.covariances), 0.0)) * 1e3
        sigmas = f"{np.median(sigma[:, 2]):9.2f} {sigma[:, 2].max():8.2f}  {np.median(sigma[:, 0]):9.3f}"
    else:
        sigmas = f"{'-':>9} {'-':>8}  {'-':>9}"
    return f"{cloud.seq:6d} {cloud.timestamp:10.3f} {len(cloud):8d} {cloud.dropped.total:8d}  {sigmas}\n"
