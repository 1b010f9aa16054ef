"""Adapters that read real public datasets as frames, and the parsing helpers they share.

- ``ingest.datasets.seven_scenes``: Microsoft 7-Scenes in the tsdf-fusion layout (Kinect v1 depth PNGs, 4x4 poses).
- ``ingest.datasets.tum``: TUM RGB-D benchmark folders (depth PNGs at 5000 units/m, groundtruth.txt).
- ``ingest.datasets.stanford``: Stanford 3D Scanning Repository range scans (PLY + ``.conf`` alignment).

Each adapter is a re-iterable object that validates what is cheap (file lists, poses, intrinsics) when it is
built, so errors come before the first frame, and reads images or scans lazily while iterating. Open one with
``open_source("dataset", path=..., layout=...)``; see ``ingest.sources.dataset``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from fusion._validation import as_non_negative_int, as_positive_int
from ingest.errors import DatasetError, FrameError
from ingest.frames import DepthFrame, PointSetFrame
from ingest.images import depth_units_to_metres, read_depth_png
from ingest.noise import NoiseModel

FloatArray = NDArray[np.float64]
EntryT = TypeVar("EntryT")
FrameT = TypeVar("FrameT", DepthFrame, PointSetFrame)


class Selection(Generic[EntryT, FrameT]):
    """Base of the adapters: the entries (frames or scans) chosen when the adapter was built, read in order
    by ``_read`` (index in the selection, entry) while iterating."""

    _entries: list[EntryT]

    def __len__(self) -> int:
        return len(self._entries)

    def __iter__(self) -> Iterator[FrameT]:
        for index, entry in enumerate(self._entries):
            yield self._read(index, entry)

    def _read(self, index: int, entry: EntryT) -> FrameT:
        raise NotImplementedError


@dataclass(frozen=True)
class DepthEntry:
    """One depth image of a dataset: its sequence number, time (s), PNG and T_world_camera (or None)."""

    seq: int
    timestamp: float
    depth_path: Path
    pose: FloatArray | None


class DepthPngFrames(Selection[DepthEntry, DepthFrame]):
    """Base of the adapters whose frames are 16-bit depth PNGs of one pinhole camera (K, noise, sensor_id,
    ``metres_per_unit`` per depth code); ``intrinsics_from`` says where K came from, for error messages."""

    K: FloatArray
    intrinsics_from: str
    noise: NoiseModel
    sensor_id: ClassVar[str]
    metres_per_unit: ClassVar[float]

    def _read(self, index: int, entry: DepthEntry) -> DepthFrame:
        depth = depth_units_to_metres(read_depth_png(entry.depth_path), metres_per_unit=self.metres_per_unit)
        try:
            return DepthFrame(
                depth=depth,
                K=self.K.copy(),
                pose=None if entry.pose is None else entry.pose.copy(),
                timestamp=entry.timestamp,
                seq=entry.seq,
                sensor_id=self.sensor_id,
                noise=self.noise,
            )
        except FrameError as exc:
            raise DatasetError(f"{entry.depth_path}: {exc} ({self.intrinsics_from})") from None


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
    as_positive_int(every, name="every")
    if limit is not None:
        as_non_negative_int(limit, name="limit")


def check_folder(path: str | Path) -> Path:
    """``path`` as a Path if it is an existing folder; DatasetError otherwise."""
    folder = Path(path)
    if not folder.exists():
        raise DatasetError(f"{folder}: dataset folder does not exist")
    if not folder.is_dir():
        raise DatasetError(f"{folder}: not a folder (a dataset source reads a dataset folder)")
    return folder
