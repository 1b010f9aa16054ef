"""``scanfuse convert``: a dataset folder (7-Scenes, TUM RGB-D) into a DepthAI recording."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from service.cli.common import Commands, fail


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "convert", help="convert a dataset folder (7-Scenes, TUM RGB-D) into a DepthAI recording"
    )
    parser.add_argument("dataset", type=Path, help="dataset folder")
    parser.add_argument("out", type=Path, help="recording folder to create, or a path ending in .tar")
    parser.add_argument("--layout", default=None, help="seven_scenes or tum (default: detected)")
    parser.add_argument("--every", type=int, default=1, help="keep every n-th frame")
    parser.add_argument("--limit", type=int, default=None, help="at most this many frames")
    parser.add_argument("--provenance", default=None, help="text stored in the manifest (source, licence)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing recording")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ingest.errors import IngestError
    from ingest.recording import convert_dataset

    def report(count: int) -> None:
        if count % 10 == 0:
            sys.stdout.write(f"  {count} frames\n")
            sys.stdout.flush()

    start = time.perf_counter()
    sys.stdout.write(f"scanfuse convert: {args.dataset} -> {args.out}\n")
    options = {name: getattr(args, name) for name in ("layout", "every", "limit", "provenance", "overwrite")}
    try:
        count = convert_dataset(args.dataset, args.out, progress=report, **options)
    except (IngestError, ValueError) as exc:
        return fail("scanfuse convert", str(exc))
    sys.stdout.write(f"done: {count} frames in {args.out.resolve()} ({time.perf_counter() - start:.1f} s)\n")
    return 0
