"""Microsoft 7-Scenes in the tsdf-fusion layout: Kinect v1 depth PNGs with camera-to-world poses.

A folder holds ``camera-intrinsics.txt`` (3x3 K as text) and, per frame, ``frame-NNNNNN.depth.png``
(640x480 uint16 millimetres; 0 = no measurement, 65535 = saturated) and ``frame-NNNNNN.pose.txt`` (4x4
T_world_camera, row-major; KinectFusion tracking, so centimetre-level accuracy). 7-Scenes was recorded at
30 Hz, so a frame's timestamp is its number / 30 s. Shotton et al., CVPR 2013; layout of
github.com/andyzeng/tsdf-fusion-python.
"""

from __future__ import annotations

import re
from pathlib import Path

from fusion.poses import check_rigid
from ingest.datasets import DepthEntry, DepthPngFrames, FloatArray, check_folder, check_selection, read_matrix
from ingest.errors import DatasetError
from ingest.noise import NoiseModel, StructuredLightNoise

SENSOR_ID = "7scenes-kinect"
FRAME_RATE_HZ = 30.0
METRES_PER_UNIT = 0.001
INTRINSICS_FILE = "camera-intrinsics.txt"
DEPTH_PATTERN = "frame-*.depth.png"
_DEPTH_NAME = re.compile(r"^frame-(\d+)\.depth\.png$")


class SevenScenesFrames(DepthPngFrames):
    """Re-iterable DepthFrames of a 7-Scenes folder, in frame-number order.

    Built eagerly: intrinsics and every selected pose file are parsed (DatasetError naming the file when one
    is missing or malformed). Depth PNGs are read while iterating. ``every`` keeps every n-th frame of the
    sorted list, ``limit`` caps how many frames are yielded.
    """

    sensor_id = SENSOR_ID
    metres_per_unit = METRES_PER_UNIT

    def __init__(self, path: str | Path, *, every: int = 1, limit: int | None = None) -> None:
        check_selection(every, limit)
        self.path = check_folder(path)
        self.K = read_intrinsics(self.path / INTRINSICS_FILE)
        self.intrinsics_from = f"intrinsics from {self.path / INTRINSICS_FILE}"
        self.noise: NoiseModel = StructuredLightNoise()
        numbered: list[tuple[int, str, Path]] = []
        for depth_path in self.path.glob(DEPTH_PATTERN):
            match = _DEPTH_NAME.match(depth_path.name)
            if match:
                numbered.append((int(match.group(1)), match.group(1), depth_path))
        if not numbered:
            raise DatasetError(f"{self.path}: no {DEPTH_PATTERN} files (7-Scenes layout)")
        numbered.sort()
        self._entries = [
            DepthEntry(number, number / FRAME_RATE_HZ, depth_path, read_pose(self.path / f"frame-{digits}.pose.txt"))
            for number, digits, depth_path in numbered[::every][:limit]
        ]

    @property
    def frame_numbers(self) -> list[int]:
        """Numbers (from the file names) of the frames this iterable yields, in order."""
        return [entry.seq for entry in self._entries]


def read_intrinsics(path: Path) -> FloatArray:
    """(3, 3) pinhole K from a 7-Scenes ``camera-intrinsics.txt``; DatasetError naming the file if malformed."""
    K = read_matrix(path, (3, 3), "camera intrinsics")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or K[2].tolist() != [0.0, 0.0, 1.0] or K[1, 0] != 0:
        raise DatasetError(f"{path}: not a pinhole intrinsic matrix (fx, fy > 0, last row 0 0 1): {K.tolist()}")
    return K


def read_pose(path: Path) -> FloatArray:
    """(4, 4) T_world_camera from a 7-Scenes ``frame-NNNNNN.pose.txt``; DatasetError naming the file otherwise."""
    return check_rigid(read_matrix(path, (4, 4), "pose"), str(path), error=DatasetError)
