"""What every source yields: depth frames from pinhole cameras, or point sets from other scanners."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fusion.poses import check_rigid
from ingest.errors import FrameError
from ingest.imu import GyroSamples
from ingest.noise import NoiseModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """One depth image seen by a pinhole camera.

    depth: (H, W) float32 metres. Invalid pixels are 0 (no measurement), +inf (the sensor's saturated or
        "too far" code, e.g. 65535 in Kinect PNGs) or NaN.
    K: (3, 3) intrinsics of *this* image (after any scaling or crop), OpenCV convention (x right, y down,
        z forward). distortion: OpenCV coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]) or None.
    pose: T_world_camera (4, 4), mapping camera to world coordinates, or None when unknown.
    timestamp: seconds (host-synchronised clock where the source has one). seq: sequence number.
    confidence: optional (H, W) per-pixel confidence, larger = more confident (DepthAI v3 semantics).
    gyro: the camera's gyroscope samples since the frame before it (``ingest.imu``), or None without an IMU.
    """

    depth: NDArray[np.float32]
    K: FloatArray
    pose: FloatArray | None
    timestamp: float
    seq: int
    sensor_id: str
    noise: NoiseModel
    distortion: FloatArray | None = None
    confidence: NDArray[np.uint8] | None = None
    ground_truth: NDArray[np.float32] | None = field(default=None, repr=False)
    gyro: GyroSamples | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        check_depth_frame(self)

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.depth.shape[0]), int(self.depth.shape[1]))


@dataclass(frozen=True, eq=False)
class PointSetFrame:
    """Points measured by a scanner that is not a pinhole camera (e.g. a laser stripe on a translation stage).

    points: (N, 3) metres in the scanner frame; view_directions: (N, 3) unit vectors from the scanner towards
    each point in the same frame; pose: T_world_scanner (4, 4) or None.
    """

    points: FloatArray
    view_directions: FloatArray
    pose: FloatArray | None
    timestamp: float
    seq: int
    sensor_id: str
    noise: NoiseModel

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise FrameError(f"{self.sensor_id} #{self.seq}: points must be (N, 3), got {self.points.shape}")
        if self.view_directions.shape != self.points.shape:
            raise FrameError(
                f"{self.sensor_id} #{self.seq}: view_directions {self.view_directions.shape} "
                f"must match points {self.points.shape}"
            )
        _check_pose(self.pose, f"{self.sensor_id} #{self.seq}")


Frame = DepthFrame | PointSetFrame


def check_depth_frame(frame: DepthFrame) -> None:
    """Raise FrameError naming the first inconsistency of a depth frame."""
    where = f"{frame.sensor_id} frame #{frame.seq}"
    depth = frame.depth
    if not isinstance(depth, np.ndarray) or depth.ndim != 2 or depth.dtype != np.float32:
        raise FrameError(
            f"{where}: depth must be a float32 (H, W) array in metres, got "
            f"{getattr(depth, 'dtype', type(depth))} {getattr(depth, 'shape', '')}"
        )
    K = frame.K
    if not isinstance(K, np.ndarray) or K.shape != (3, 3) or not np.isfinite(K).all():
        raise FrameError(f"{where}: K must be a finite (3, 3) matrix, got {getattr(K, 'shape', K)!r}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0) or K[2, 2] != 1 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
        raise FrameError(f"{where}: K is not a pinhole intrinsic matrix (fx, fy > 0, last row 0 0 1): {K.tolist()}")
    height, width = depth.shape
    # The principal point of a camera lies inside its image; one that does not means K belongs to another size.
    if not (0 < cx < width and 0 < cy < height):
        raise FrameError(
            f"{where}: intrinsics do not fit a {width}x{height} image (principal point {cx:.1f}, {cy:.1f}); "
            "they were probably calibrated for another resolution"
        )
    if frame.confidence is not None and frame.confidence.shape != depth.shape:
        raise FrameError(f"{where}: confidence {frame.confidence.shape} does not match depth {depth.shape}")
    if frame.distortion is not None:
        d = frame.distortion
        if d.ndim != 1 or not np.isfinite(d).all():
            raise FrameError(f"{where}: distortion must be a finite 1-D coefficient vector")
        if len(d) > 8 and np.any(d[8:] != 0):
            raise FrameError(f"{where}: thin-prism and tilt distortion terms (coefficients 9-14) are not supported")
    _check_pose(frame.pose, where)


def _check_pose(pose: FloatArray | None, where: str) -> None:
    if pose is None:
        return
    if not isinstance(pose, np.ndarray):
        raise FrameError(f"{where}: pose must be a finite (4, 4) numpy array or None, got {type(pose).__name__}")
    check_rigid(pose, f"{where}: pose", error=FrameError)
