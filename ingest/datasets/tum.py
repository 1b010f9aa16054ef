"""TUM RGB-D benchmark folders (Sturm et al., IROS 2012): depth PNGs with motion-capture ground truth.

Layout (vision.in.tum.de/data/datasets/rgbd-dataset/file_formats):
- ``depth/<timestamp>.png``: 640x480 uint16, 5000 units per metre (5000 = 1 m), 0 = no measurement; the
  depth is registered to the colour camera by OpenNI. ``depth.txt`` (``timestamp filename`` lines, ``#``
  comments) lists them; when present it is used instead of listing ``depth/``.
- ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw`` lines (``#`` comments), the pose of the colour
  camera's optical centre in the motion-capture world, i.e. T_world_camera with a scalar-last quaternion.
  Each depth frame takes the pose with the nearest timestamp, if it is within ``max_time_difference``
  (0.02 s, as TUM's associate.py); frames with none are skipped and counted in ``skipped_without_pose``.
  Without groundtruth.txt every frame has pose None.

Intrinsics (fx, fy, cx, cy) default to TUM's published per-sensor calibration, chosen by the folder name
(``rgbd_dataset_freiburg1_xyz`` -> freiburg1), else the PrimeSense/OpenNI default that TUM's page gives for
its pre-registered depth. TUM's fr1/fr2 calibrations also list distortion coefficients; they are not applied,
as TUM recommends for the pre-registered depth images (undistorting them is not trivial).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fusion._validation import as_non_negative_float
from ingest.datasets import DepthEntry, DepthPngFrames, FloatArray, check_folder, check_selection
from ingest.errors import DatasetError
from ingest.noise import NoiseModel, StructuredLightNoise
from ingest.trajectories import LINE_FORMAT, data_lines, read_tum_trajectory

SENSOR_ID = "tum-kinect"
UNITS_PER_METRE = 5000.0
DEFAULT_MAX_TIME_DIFFERENCE_S = 0.02
# TUM RGB-D's published calibrations (fx, fy, cx, cy) in pixels at 640x480.
TUM_INTRINSICS: dict[str, tuple[float, float, float, float]] = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
PRIMESENSE_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)
DEPTH_FOLDER = "depth"
DEPTH_LIST = "depth.txt"
GROUNDTRUTH = "groundtruth.txt"


def default_intrinsics(folder: Path) -> tuple[float, float, float, float]:
    """TUM's calibration for the sensor named in the folder name (freiburg1/2/3), else the PrimeSense default."""
    name = folder.resolve().name.lower()
    for sensor, intrinsics in TUM_INTRINSICS.items():
        if sensor in name:
            return intrinsics
    return PRIMESENSE_DEFAULT_INTRINSICS


class TumFrames(DepthPngFrames):
    """Re-iterable DepthFrames of a TUM RGB-D folder, in timestamp order.

    Built eagerly: the depth list and groundtruth.txt are parsed and associated (DatasetError naming the file
    and line of anything malformed); depth PNGs are read while iterating. ``every`` keeps every n-th depth
    frame; ``limit`` caps the frames yielded. ``skipped_without_pose``: frames dropped for lack of a pose
    within ``max_time_difference`` seconds (among those considered before ``limit`` was reached).
    """

    sensor_id = SENSOR_ID
    metres_per_unit = 1.0 / UNITS_PER_METRE

    def __init__(
        self,
        path: str | Path,
        *,
        intrinsics: Sequence[float] | None = None,
        max_time_difference: float = DEFAULT_MAX_TIME_DIFFERENCE_S,
        every: int = 1,
        limit: int | None = None,
    ) -> None:
        check_selection(every, limit)
        window = as_non_negative_float(max_time_difference, name="max_time_difference")
        self.path = check_folder(path)
        self.intrinsics = _intrinsics(self.path if intrinsics is None else intrinsics)
        fx, fy, cx, cy = self.intrinsics
        self.K: FloatArray = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.intrinsics_from = f"intrinsics {self.intrinsics}"
        self.noise: NoiseModel = StructuredLightNoise()
        depth_frames = list_depth_frames(self.path)[::every]
        groundtruth_path = self.path / GROUNDTRUTH
        self.has_groundtruth = groundtruth_path.is_file()
        self.skipped_without_pose = 0
        self._entries: list[DepthEntry] = []
        if not self.has_groundtruth:
            self._entries = [DepthEntry(i, t, p, None) for i, t, p in depth_frames[:limit]]
            return
        times, poses = read_groundtruth(groundtruth_path)
        for index, timestamp, depth_path in depth_frames:
            if limit is not None and len(self._entries) >= limit:
                break
            nearest = _nearest(times, timestamp)
            if abs(times[nearest] - timestamp) > window:
                self.skipped_without_pose += 1
                continue
            self._entries.append(DepthEntry(index, timestamp, depth_path, poses[nearest]))

    @property
    def timestamps(self) -> list[float]:
        """Timestamps (s since the Unix epoch) of the frames this iterable yields, in order."""
        return [entry.timestamp for entry in self._entries]


def _intrinsics(source: Path | Sequence[float]) -> tuple[float, float, float, float]:
    if isinstance(source, Path):
        return default_intrinsics(source)
    if isinstance(source, str | bytes):
        raise ValueError(f"intrinsics must be four numbers (fx, fy, cx, cy), got the string {source!r}")
    try:
        values = tuple(float(v) for v in source)
    except (TypeError, ValueError):
        raise ValueError(f"intrinsics must be four numbers (fx, fy, cx, cy), got {source!r}") from None
    if len(values) != 4 or not all(math.isfinite(v) for v in values) or values[0] <= 0 or values[1] <= 0:
        raise ValueError(f"intrinsics must be four finite numbers (fx, fy, cx, cy) with fx, fy > 0, got {source!r}")
    return values[0], values[1], values[2], values[3]


def list_depth_frames(folder: Path) -> list[tuple[int, float, Path]]:
    """(index, timestamp, path) of every depth image, sorted by timestamp, from depth.txt or depth/*.png."""
    listing = folder / DEPTH_LIST
    frames: list[tuple[float, Path]] = []
    if listing.is_file():
        for lineno, words in data_lines(_read_text(listing)):
            if len(words) != 2:
                raise DatasetError(f"{listing}, line {lineno}: expected 'timestamp filename', got {' '.join(words)!r}")
            timestamp = _timestamp(words[0], f"{listing}, line {lineno}")
            depth_path = folder / words[1]
            if not depth_path.is_file():
                raise DatasetError(f"{listing}, line {lineno}: lists {words[1]!r}, which does not exist")
            frames.append((timestamp, depth_path))
    elif (folder / DEPTH_FOLDER).is_dir():
        for depth_path in (folder / DEPTH_FOLDER).glob("*.png"):
            frames.append((_timestamp(depth_path.stem, f"{depth_path}: file name"), depth_path))
    else:
        raise DatasetError(f"{folder}: neither {DEPTH_LIST} nor a {DEPTH_FOLDER}/ folder (TUM RGB-D layout)")
    if not frames:
        raise DatasetError(f"{folder}: no depth images (TUM RGB-D layout: {DEPTH_LIST} or {DEPTH_FOLDER}/*.png)")
    frames.sort(key=lambda frame: frame[0])
    return [(index, timestamp, depth_path) for index, (timestamp, depth_path) in enumerate(frames)]


def read_groundtruth(path: Path) -> tuple[FloatArray, FloatArray]:
    """Timestamps (M,) sorted ascending and their T_world_camera (M, 4, 4) poses from a TUM groundtruth.txt."""
    times, poses = read_tum_trajectory(_read_text(path), str(path), error=DatasetError)
    if not len(times):
        raise DatasetError(f"{path}: no poses (expected '{LINE_FORMAT}' lines)")
    return times, poses


def _nearest(sorted_times: FloatArray, timestamp: float) -> int:
    """Index of the entry of ``sorted_times`` (M,) closest to ``timestamp``."""
    right = int(np.searchsorted(sorted_times, timestamp))
    if right == 0:
        return 0
    if right == len(sorted_times):
        return right - 1
    return right if sorted_times[right] - timestamp < timestamp - sorted_times[right - 1] else right - 1


def _timestamp(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DatasetError(f"{where}: {text!r} is not a timestamp in seconds") from None
    if not math.isfinite(value):
        raise DatasetError(f"{where}: {text!r} is not a finite timestamp")
    return value


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from None
