"""``scanfuse record``: depth from a connected OAK into a recording, with DepthAI's RecordMessage."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from service.cli.common import Commands, fail


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser("record", help="record depth from a connected OAK with DepthAI's RecordMessage")
    parser.add_argument("--out", type=Path, required=True, help="recording folder to create")
    parser.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this many seconds (default 10)")
    parser.add_argument("--device", default=None, help="device id or IP (default: the first one found)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ingest.errors import DeviceError
    from ingest.sources.oak import StereoSettings, record_from_device

    seconds = 10.0 if args.seconds is None and args.frames is None else args.seconds
    try:
        seen = record_from_device(
            str(args.out), settings=StereoSettings(), frames=args.frames, duration_s=seconds, device_id=args.device
        )
    except DeviceError as exc:
        return fail("scanfuse record", str(exc))
    sys.stdout.write(f"recorded {seen} depth frames into {args.out.resolve()}\n")
    return 0
