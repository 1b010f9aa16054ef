"""``scanfuse figures``: PNG reproductions of the paper's Figures 3-8 and 10 (see :mod:`service.cli.paper_figures`)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from service.cli.common import Commands, add_scale_option, fail


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser("figures", help="write PNG reproductions of the paper's Figures 3-8 and 10")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: $SCANFUSE_OUT_DIR/figures)")
    add_scale_option(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from service.cli.paper_figures import write_all
    from service.settings import Settings, analysis_options

    name = "scanfuse figures"
    settings = Settings()
    out = args.out if args.out is not None else settings.out_dir / "figures"
    scale = settings.analysis.scale if args.scale is None else args.scale
    if not scale > 0:
        return fail(name, f"--scale must be positive, got {scale}", 2)
    start = time.perf_counter()
    sys.stdout.write(f"{name}: writing 7 figures into {out}/\n")

    def report(path: str) -> None:
        sys.stdout.write(f"  wrote {path}\n")

    try:
        paths = write_all(out, scale=scale, progress=report, **analysis_options(settings))
    except OSError as exc:
        return fail(name, f"cannot write into {out}: {exc}")
    sys.stdout.write(f"done: {len(paths)} images in {out.resolve()} ({time.perf_counter() - start:.1f} s)\n")
    return 0
