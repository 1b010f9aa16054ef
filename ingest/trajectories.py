"""TUM trajectories: ``timestamp tx ty tz qx qy qz qw`` lines, camera to world, scalar-last quaternions.

The format of the TUM RGB-D benchmark (vision.in.tum.de/data/datasets/rgbd-dataset/file_formats), used by
its ``groundtruth.txt`` and by a recording's ``poses.txt``. Blank lines and ``#`` comments are skipped.

One rule for quaternions, the one TUM's own tools follow: each is normalised (files round them to a few
decimals, so their length is 1 only to about 1e-4); a zero or non-finite one is an error naming its line.
Poses come back sorted by timestamp (a stable sort: equal timestamps keep the file's order).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.poses import quaternion_from_rotation, rotation_from_quaternion, unit_quaternion

FloatArray = NDArray[np.float64]

LINE_FORMAT = "timestamp tx ty tz qx qy qz qw"
HEADER = f"# {LINE_FORMAT}  (camera to world, written by scanfuse)"


def data_lines(text: str) -> Iterator[tuple[int, list[str]]]:
    """(1-based line number, words) of the non-blank, non-comment lines of a TUM text file."""
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            yield lineno, stripped.split()


def read_tum_trajectory(
    text: str, where: str, *, error: type[ValueError] = ValueError
) -> tuple[FloatArray, FloatArray]:
    """Timestamps (M,) ascending and their camera-to-world poses (M, 4, 4) from TUM trajectory text.

    ``error`` (e.g. RecordingError, DatasetError) is raised naming ``where`` and the line of a malformed row.
    No rows gives empty arrays: whether that is an error is the caller's call.
    """
    stamps: list[float] = []
    rows: list[list[float]] = []
    for lineno, words in data_lines(text):
        line = f"{where}, line {lineno}"
        if len(words) != 8:
            raise error(f"{line}: expected 8 numbers '{LINE_FORMAT}', got {len(words)}")
        try:
            values = [float(word) for word in words]
        except ValueError:
            raise error(f"{line}: not a number in {' '.join(words)!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise error(f"{line}: NaN or inf in {' '.join(words)!r}")
        unit_quaternion(values[4:], line, error=error)
        stamps.append(values[0])
        rows.append(values[1:])
    table = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    order = np.argsort(np.asarray(stamps), kind="stable")
    table = table[order]
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    if len(table):
        poses[:, :3, :3] = rotation_from_quaternion(table[:, 3:], where, error=error)
        poses[:, :3, 3] = table[:, :3]
    return np.asarray(stamps, dtype=np.float64)[order], poses


def format_tum_trajectory(stamps: Iterable[float], poses: Iterable[ArrayLike]) -> str:
    """TUM trajectory text, a header line then one line per pose; rotations go through the nearest rotation."""
    lines = [HEADER]
    for stamp, pose in zip(stamps, poses, strict=True):
        matrix = np.asarray(pose, dtype=np.float64)
        q = quaternion_from_rotation(matrix[:3, :3])
        lines.append(f"{stamp:.6f} " + " ".join(f"{v:.9g}" for v in (*matrix[:3, 3], *q)))
    return "\n".join(lines) + "\n"
