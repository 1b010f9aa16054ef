"""Adapters that read real public datasets as frames, and the parsing helpers they share.

- ``ingest.datasets.seven_scenes``: Microsoft 7-Scenes in the tsdf-fusion layout (Kinect v1 depth PNGs, 4x4 poses).
- ``ingest.datasets.tum``: TUM RGB-D benchmark folders (depth PNGs at 5000 units/m, groundtruth.txt).
- ``ingest.datasets.stanford``: Stanford 3D Scanning Repository range scans (PLY + ``.conf`` alignment).

Each adapter is a re-iterable object that validates what is cheap (file lists, poses, intrinsics) when it is
built, so errors come before the first frame, and reads images or scans lazily while iterating. Open one with
``open_source("dataset", path=..., layout=...)``; see ``ingest.sources.dataset``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ingest.errors import DatasetError

FloatArray = NDArray[np.float64]


def read_matrix(path: Path, shape: tuple[int, int], what: str) -> FloatArray:
    """A whitespace-separated text matrix of exactly ``shape``, finite; DatasetError naming the file otherwise."""
    try:
        text = path.read_text(encoding="ascii", errors="strict")
    except FileNotFoundError:
        raise DatasetError(f"{path}: {what} file does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read the {what} file: {exc}") from None
    rows = [line.split() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    try:
        values = [[float(word) for word in row] for row in rows]
    except ValueError as exc:
        raise DatasetError(f"{path}: malformed {what}: {exc}") from None
    if len(values) != shape[0] or any(len(row) != shape[1] for row in values):
        found = f"{len(values)} rows of " + "/".join(sorted({str(len(row)) for row in values}) or ["0"]) + " numbers"
        raise DatasetError(f"{path}: malformed {what}: expected {shape[0]} rows of {shape[1]} numbers, found {found}")
    matrix = np.array(values, dtype=np.float64)
    if not np.isfinite(matrix).all():
        raise DatasetError(f"{path}: malformed {what}: contains NaN or inf")
    return matrix


def check_selection(every: int, limit: int | None) -> None:
    """Validate the ``every`` / ``limit`` options shared by the adapters."""
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 0):
        raise ValueError(f"limit must be a non-negative integer or None, got {limit!r}")


def check_folder(path: str | Path) -> Path:
    """``path`` as a Path if it is an existing folder; DatasetError otherwise."""
    folder = Path(path)
    if not folder.exists():
        raise DatasetError(f"{folder}: dataset folder does not exist")
    if not folder.is_dir():
        raise DatasetError(f"{folder}: not a folder (a dataset source reads a dataset folder)")
    return folder
