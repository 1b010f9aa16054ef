"""The ``scanfuse`` command line. Heavy modules are imported inside each command, so --help is fast."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from service.cli import (
    batch,
    convert,
    devices,
    export,
    figures,
    inspect,
    merge,
    reconstruct,
    record,
    replay,
    resample,
    serve,
    simulate,
    stream,
)
from service.runtime import limit_blas_threads, limit_malloc_arenas

# one module per command, each with add_parser(commands) and the run(args) -> exit code it sets as `func`
COMMANDS = (
    figures, devices, serve, stream, simulate, replay, merge, batch, inspect, resample, reconstruct, record, convert,
    export,
)  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command ``argv`` names (default: sys.argv[1:]); returns its exit code."""
    parser = argparse.ArgumentParser(prog="scanfuse", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(commands)
    args = parser.parse_args(argv)
    limit_blas_threads()
    limit_malloc_arenas()
    code: int = args.func(args)
    return code


__all__ = ["COMMANDS", "main"]
