"""``scanfuse devices``: the connected OAK devices."""

from __future__ import annotations

import argparse
import sys

from service.cli.common import Commands, fail


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser("devices", help="list connected OAK devices (exit code 1 when there are none)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ingest.errors import DeviceError
    from ingest.sources.oak import list_devices

    name = "scanfuse devices"
    try:
        devices = list_devices()
    except DeviceError as exc:
        return fail(name, str(exc))
    if not devices:
        return fail(name, "no OAK device found (USB or network). Connect one and try again.")
    for device in devices:
        sys.stdout.write(f"{device.device_id}  {device.name}  {device.platform}  {device.state}\n")
    return 0
