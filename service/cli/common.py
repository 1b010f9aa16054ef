"""What several commands share: the sub-parser type, error lines, the merge options."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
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


def add_scale_option(parser: argparse.ArgumentParser, meaning: str = "global scale of Eq. 11") -> None:
    """--scale, whose default is SCANFUSE_ANALYSIS__SCALE (1.5)."""
    parser.add_argument("--scale", type=float, default=None, help=f"{meaning} (default 1.5, SCANFUSE_ANALYSIS__SCALE)")
