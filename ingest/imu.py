"""Gyroscope samples from an OAK's IMU (DepthAI ``IMUData`` messages), in the depth camera's frame.

A live OAK streams them from DepthAI's IMU node beside its depth (``ingest.sources.oak``); recordings made with
DepthAI's ``RecordMessage`` replay them through ``ReplayMessage``. ``frames_from_queues`` hands each depth frame
the samples that came since the frame before it (``DepthFrame.gyro``), and a session without poses turns them
into the rotation prior of tracking (``fusion.poses.integrate_gyro``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ingest.errors import FrameError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class GyroSamples:
    """timestamps (N,) seconds, increasing, on the depth frames' clock; rates (N, 3) rad/s about the depth
    camera's axes (x right, y down, z forward)."""

    timestamps: FloatArray
    rates: FloatArray

    def __post_init__(self) -> None:
        if self.timestamps.ndim != 1 or self.rates.shape != (len(self.timestamps), 3):
            raise FrameError(f"gyro: timestamps (N,) and rates (N, 3) needed, got {self.timestamps.shape} and "
                             f"{self.rates.shape}")  # fmt: skip
        if not (np.isfinite(self.timestamps).all() and np.isfinite(self.rates).all()):
            raise FrameError("gyro: timestamps and rates must be finite")
        if np.any(np.diff(self.timestamps) < 0):
            raise FrameError("gyro: timestamps must not decrease")

    def __len__(self) -> int:
        return len(self.timestamps)

    @staticmethod
    def empty() -> GyroSamples:
        return GyroSamples(np.zeros(0), np.zeros((0, 3)))

    def since(self, start: float) -> GyroSamples:
        """The samples after ``start`` and the last one at or before it (the rate then)."""
        first = max(int(np.searchsorted(self.timestamps, start, side="right")) - 1, 0)
        return GyroSamples(self.timestamps[first:], self.rates[first:])

    def joined(self, later: GyroSamples) -> GyroSamples:
        """These samples followed by ``later``'s that come after them."""
        if len(self) == 0:
            return later
        keep = later.timestamps > self.timestamps[-1]
        return GyroSamples(
            np.concatenate([self.timestamps, later.timestamps[keep]]), np.vstack([self.rates, later.rates[keep]])
        )


def gyro_from_imudata(messages: Iterable[Any], *, rotation_camera_imu: ArrayLike) -> GyroSamples:
    """The gyroscope reports of DepthAI ``IMUData`` messages, sorted by time, rotated into the camera frame by
    ``rotation_camera_imu`` (3, 3) (``imu_to_camera_rotation``). Reports without a gyroscope reading (timestamp
    0) are skipped; a message of another type is a FrameError."""
    import depthai as dai

    rotation = np.asarray(rotation_camera_imu, dtype=np.float64)
    if rotation.shape != (3, 3) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6):
        raise ValueError(f"rotation_camera_imu must be a (3, 3) rotation, got {rotation.tolist()}")
    times, rates = [], []
    for message in messages:
        if not isinstance(message, dai.IMUData):
            raise FrameError(f"expected IMUData messages, got {type(message).__name__}")
        for packet in message.packets:
            report = packet.gyroscope
            stamp = report.getTimestamp().total_seconds()
            if stamp <= 0:
                continue
            times.append(stamp)
            rates.append((report.x, report.y, report.z))
    if not times:
        return GyroSamples.empty()
    order = np.argsort(np.asarray(times), kind="stable")
    return GyroSamples(np.asarray(times)[order], (np.asarray(rates, dtype=np.float64) @ rotation.T)[order])


def imu_to_camera_rotation(calibration: Any, socket: Any) -> FloatArray:
    """R_camera_imu (3, 3) from a DepthAI ``CalibrationHandler``'s IMU extrinsics towards the camera ``socket``."""
    extrinsics = np.asarray(calibration.getImuToCameraExtrinsics(socket, True), dtype=np.float64)
    return np.asarray(extrinsics[:3, :3])
