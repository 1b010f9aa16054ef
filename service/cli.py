"""The ``scanfuse`` command line. Heavy modules are imported inside each command, so --help is fast."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="scanfuse", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    figures = commands.add_parser("figures", help="write PNG reproductions of the paper's Figures 3-7")
    figures.add_argument("--out", type=Path, default=None, help="output folder (default: $SCANFUSE_OUT_DIR/figures)")
    figures.add_argument("--scale", type=float, default=None, help="global scale of Eq. 11 (default 1.5)")
    args = parser.parse_args(argv)
    if args.command == "figures":
        return _figures(args)
    parser.error(f"unknown command {args.command!r}")
    return 2


def _figures(args: argparse.Namespace) -> int:
    from service.figures import write_all
    from service.settings import Settings, analysis_options

    settings = Settings()
    out = args.out if args.out is not None else settings.out_dir / "figures"
    scale = 1.5 if args.scale is None else args.scale
    if not scale > 0:
        sys.stderr.write(f"scanfuse figures: --scale must be positive, got {scale}\n")
        return 2
    start = time.perf_counter()
    sys.stdout.write(f"scanfuse figures: writing 5 figures into {out}/\n")

    def report(path: str) -> None:
        sys.stdout.write(f"  wrote {path}\n")

    try:
        paths = write_all(out, scale=scale, progress=report, **analysis_options(settings))
    except OSError as exc:
        sys.stderr.write(f"scanfuse figures: cannot write into {out}: {exc}\n")
        return 1
    sys.stdout.write(f"done: {len(paths)} images in {out.resolve()} ({time.perf_counter() - start:.1f} s)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
