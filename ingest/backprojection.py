"""Depth frame -> world-frame points (N, 3) and per-point noise covariances (N, 3, 3), vectorised."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from fusion._validation import as_positive_int
from ingest._kernels import backproject_rays, incidence_angles
from ingest.errors import FrameError
from ingest.frames import DepthFrame, Frame, PointSetFrame
from ingest.noise import ray_aligned_covariances

FloatArray = NDArray[np.float64]
# Eq. 11's sigma_i of the frame's own fits, in footprints (pixel spacings at the pixel's depth). Measured on the
# shipped recording's first frame, 5x5 window: mean confidence 0.76 as recorded, 0.59 with 2 mm and 0.47 with
# 5 mm of extra depth noise; 1.5 footprints gives 0.86 / 0.62 / 0.51, 3 gives 0.67 / 0.59 / 0.52 (flatter), and
# a 3x3 window rises again at 5 mm (its neighbours leave the kernel's 3 sigma reach): 2 separates best.
FIT_KERNEL_PX = 2.0


@dataclass(frozen=True)
class DroppedPixels:
    """How many pixels of a frame were not turned into points, by reason."""

    zero: int = 0
    saturated: int = 0
    nan: int = 0
    out_of_range: int = 0
    low_confidence: int = 0

    @property
    def total(self) -> int:
        return self.zero + self.saturated + self.nan + self.out_of_range + self.low_confidence


@dataclass(frozen=True, eq=False)
class PointSet:
    """The points of one frame. Unpacks as ``points, covariances = frame_to_points(frame)``.

    points: (N, 3) float64, world frame (camera frame when ``in_world`` is False, i.e. the pose was None).
    covariances: (N, 3, 3) float64 noise covariances Omega_i in the same frame (Sec. 4 of the paper).
    pixels: (N,) flat indices into the (strided) depth image, or None for point-set frames.
    viewpoint: (3,) position of the camera in the same frame as the points.
    confidence: (N,) float64 in [0, 1] per point, or None (no fit asked for, or a point-set frame): the
    frame's own local fit, 1 - 3 lambda_i (``fusion.grid_fits`` over the pixel's image window), times the
    sensor's confidence map mapped to [0, 1] (``map_confidence``) when the frame has one. For the fidelity
    weights of Sec. 6.2 (``FusedCloud.integrate(..., confidence=)``).
    """

    points: FloatArray
    covariances: FloatArray
    pixels: NDArray[np.int64] | None
    dropped: DroppedPixels
    in_world: bool
    viewpoint: FloatArray
    seq: int
    timestamp: float
    sensor_id: str
    confidence: FloatArray | None = None

    def __iter__(self) -> Iterator[FloatArray]:
        yield self.points
        yield self.covariances

    def __len__(self) -> int:
        return len(self.points)


def frame_to_points(
    frame: Frame,
    *,
    stride: int = 1,
    min_depth_m: float = 0.0,
    max_depth_m: float = math.inf,
    min_confidence: int | None = None,
    fit_radius_px: int | None = None,
    fit_kernel_px: float = FIT_KERNEL_PX,
) -> PointSet:
    """Back-project a frame's valid pixels and give each point its sensor's ray-aligned noise covariance.

    Valid pixels have finite depth in (min_depth_m, max_depth_m] and, when ``min_confidence`` is set and the
    frame has a confidence map, confidence >= min_confidence. ``stride`` > 1 keeps every stride-th row and
    column. Dropped pixels are counted in ``PointSet.dropped``.

    ``fit_radius_px`` (r, e.g. 2 for a 5x5 window of the strided image) gives every point a
    ``PointSet.confidence``: 1 - 3 lambda_i of its window's valid points (Eq. 3, Sec. 3.2; Eq. 11's sigma_i
    = ``fit_kernel_px`` footprints z_i * stride / fx, the grid's spacing at the pixel's depth), times the
    frame's confidence map through ``map_confidence`` when it has one. None (the default): no confidence.
    """
    if isinstance(frame, PointSetFrame):
        return _point_set_to_points(frame)
    if not isinstance(frame, DepthFrame):
        raise TypeError(f"frame_to_points needs a DepthFrame or PointSetFrame, got {type(frame).__name__}")
    stride = as_positive_int(stride, name="stride")
    if fit_radius_px is not None:
        fit_radius_px = as_positive_int(fit_radius_px, name="fit_radius_px")
        if not (math.isfinite(fit_kernel_px) and fit_kernel_px > 0):
            raise ValueError(f"fit_kernel_px must be finite and > 0, got {fit_kernel_px}")
    if not (0 <= min_depth_m < max_depth_m):
        raise ValueError(f"need 0 <= min_depth_m < max_depth_m, got {min_depth_m} and {max_depth_m}")

    depth = np.ascontiguousarray(frame.depth[::stride, ::stride])  # one layout for the kernels at any stride
    height, width = depth.shape
    flat = depth.ravel()
    with np.errstate(invalid="ignore"):
        valid = (flat > min_depth_m) & (flat <= max_depth_m) & np.isfinite(flat)
    dropped_confidence = 0
    if min_confidence is not None and frame.confidence is not None:
        confident = frame.confidence[::stride, ::stride].ravel() >= min_confidence
        dropped_confidence = int(np.count_nonzero(valid & ~confident))
        valid &= confident
    pixels = np.flatnonzero(valid)
    n_zero = int(np.count_nonzero(flat == 0))
    n_nan = int(np.count_nonzero(np.isnan(flat)))
    n_inf = int(np.count_nonzero(np.isposinf(flat)))
    dropped = DroppedPixels(
        zero=n_zero,
        saturated=n_inf,
        nan=n_nan,
        out_of_range=flat.size - len(pixels) - dropped_confidence - n_zero - n_nan - n_inf,
        low_confidence=dropped_confidence,
    )

    x_grid, y_grid, range_grid = _ray_grid(
        height, width, tuple(frame.K.ravel()), stride, None if frame.distortion is None else tuple(frame.distortion)
    )
    z = flat[pixels].astype(np.float64)
    incidence = None
    if frame.noise.uses_incidence:
        incidence = incidence_angles(depth, x_grid, y_grid, pixels)
    sigma_lateral, sigma_depth = frame.noise.sigmas(depth=z, incidence=incidence, focal_px=float(frame.K[0, 0]))
    range_over_z = range_grid[pixels]
    if frame.noise.axial_along_ray:
        sigma_depth = sigma_depth / range_over_z  # the kernel scales depth sigmas by range / z

    if frame.pose is None:
        rotation, translation = np.eye(3), np.zeros(3)
    else:
        rotation, translation = np.ascontiguousarray(frame.pose[:3, :3]), np.ascontiguousarray(frame.pose[:3, 3])
    points = np.empty((len(pixels), 3))
    covariances = np.empty((len(pixels), 3, 3))
    backproject_rays(
        z,
        x_grid[pixels],
        y_grid[pixels],
        range_over_z,
        np.ascontiguousarray(sigma_lateral, dtype=np.float64),
        np.ascontiguousarray(sigma_depth, dtype=np.float64),
        rotation,
        translation,
        points,
        covariances,
    )
    confidence = None
    if fit_radius_px is not None:
        fit = _grid_fit_confidence(
            flat, valid, x_grid, y_grid, pixels, (height, width), fx_per_px=float(frame.K[0, 0]) / stride,
            radius_px=fit_radius_px, kernel_px=fit_kernel_px,
        )  # fmt: skip
        sensor = None if frame.confidence is None else frame.confidence[::stride, ::stride].ravel()[pixels]
        confidence = fit if sensor is None else fit * map_confidence(sensor)
    return PointSet(
        points=points,
        covariances=covariances,
        pixels=pixels,
        dropped=dropped,
        in_world=frame.pose is not None,
        viewpoint=translation.copy(),
        seq=frame.seq,
        timestamp=frame.timestamp,
        sensor_id=frame.sensor_id,
        confidence=confidence,
    )


def map_confidence(values: NDArray[np.uint8]) -> FloatArray:
    """A DepthAI v3 confidence map (uint8, larger = surer; StereoDepth's default threshold keeps values
    over 55) as a factor in [0, 1]: value / 255, linear, so that 255 leaves the frame's own fit as it is."""
    return np.asarray(values, dtype=np.float64) * (1.0 / 255.0)


def _grid_fit_confidence(
    depth: NDArray[np.floating[Any]],
    kept: NDArray[np.bool_],
    x_over_z: FloatArray,
    y_over_z: FloatArray,
    pixels: NDArray[np.int64],
    shape: tuple[int, int],
    *,
    fx_per_px: float,
    radius_px: int,
    kernel_px: float,
) -> FloatArray:
    """1 - 3 lambda_i of each kept pixel's window of kept pixels, in the camera frame (N,).

    depth, kept, x_over_z, y_over_z: flat (H*W,) over the strided image; pixels: the kept ones' indices."""
    from fusion.frame_fits import grid_fits_planes  # loaded (with its compiled kernels) only when fits are asked for

    planes = np.empty((4, len(depth)), dtype=np.float32)  # x, y, z, sigma_i
    _camera_planes(depth, kept, x_over_z, y_over_z, kernel_px / fx_per_px, planes)
    x, y, z, sigma = (plane.reshape(shape) for plane in planes)
    fits = grid_fits_planes(x, y, z, sigma_m=sigma, radius_px=radius_px)
    return np.asarray(1.0 - 3.0 * fits.variation.ravel()[pixels])


@njit(cache=True, nogil=True)
def _camera_planes(
    depth: NDArray[np.floating[Any]],
    kept: NDArray[np.bool_],
    x_over_z: FloatArray,
    y_over_z: FloatArray,
    sigma_per_depth: float,
    planes: NDArray[np.float32],
) -> None:
    """Fill planes (4, N) float32 with the camera-frame x, y, z of each kept pixel and its kernel sigma
    ``sigma_per_depth * z``; NaN coordinates (and sigma 1) where a pixel is not kept. Inputs flat (N,).
    One compiled pass (the numpy scatter it replaced cost ~15 ms more a 640x480 frame)."""
    for i in range(depth.shape[0]):
        if kept[i]:
            z = np.float64(depth[i])
            planes[0, i] = x_over_z[i] * z
            planes[1, i] = y_over_z[i] * z
            planes[2, i] = z
            planes[3, i] = sigma_per_depth * z
        else:
            planes[0, i] = np.nan
            planes[1, i] = np.nan
            planes[2, i] = np.nan
            planes[3, i] = 1.0


def pixel_rays(
    *, height: int, width: int, K: FloatArray, distortion: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Normalised image coordinates (x/z, y/z) of every pixel centre, each (H, W), after undistortion."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    if distortion is not None and np.any(distortion != 0):
        x, y = _undistort(x, y, np.asarray(distortion, dtype=np.float64))
    return x, y


@lru_cache(maxsize=8)
def _ray_grid(
    height: int, width: int, k_flat: tuple[float, ...], stride: int, distortion: tuple[float, ...] | None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    K = np.array(k_flat).reshape(3, 3)
    x, y = pixel_rays(
        height=height * stride,
        width=width * stride,
        K=K,
        distortion=None if distortion is None else np.array(distortion),
    )
    x, y = x[::stride, ::stride][:height, :width], y[::stride, ::stride][:height, :width]
    x, y = np.ascontiguousarray(x).ravel(), np.ascontiguousarray(y).ravel()
    return x, y, np.sqrt(1.0 + x * x + y * y)


def _undistort(x: FloatArray, y: FloatArray, coefficients: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Invert OpenCV's radial-tangential (and rational) model by fixed-point iteration."""
    c = np.zeros(8)
    c[: min(8, len(coefficients))] = coefficients[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = c
    xu, yu = x.copy(), y.copy()
    for _ in range(20):
        r2 = xu * xu + yu * yu
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        dx = 2 * p1 * xu * yu + p2 * (r2 + 2 * xu * xu)
        dy = p1 * (r2 + 2 * yu * yu) + 2 * p2 * xu * yu
        xu, yu = (x - dx) / radial, (y - dy) / radial
    return xu, yu


def _point_set_to_points(frame: PointSetFrame) -> PointSet:
    distance = np.einsum("ij,ij->i", frame.points, frame.view_directions)
    sigma_lateral, sigma_axial = frame.noise.sigmas(depth=distance, incidence=None, focal_px=None)
    points, rays, viewpoint = frame.points, frame.view_directions, np.zeros(3)
    if frame.pose is not None:
        rotation, translation = frame.pose[:3, :3], frame.pose[:3, 3]
        points = points @ rotation.T + translation
        rays = rays @ rotation.T
        viewpoint = translation.copy()
    if not np.isfinite(points).all():
        raise FrameError(f"{frame.sensor_id} #{frame.seq}: points contain NaN or inf")
    return PointSet(
        points=points,
        covariances=ray_aligned_covariances(rays=rays, sigma_lateral=sigma_lateral, sigma_axial=sigma_axial),
        pixels=None,
        dropped=DroppedPixels(),
        in_world=frame.pose is not None,
        viewpoint=viewpoint,
        seq=frame.seq,
        timestamp=frame.timestamp,
        sensor_id=frame.sensor_id,
    )


def no_return_rays(
    frame: DepthFrame,
    *,
    pose: NDArray[Any],
    range_m: float,
    max_rays: int = 2048,
    min_depth_m: float = 0.0,
    max_depth_m: float = math.inf,
) -> FloatArray:
    """(N, 3) world points ``range_m`` along the rays of the frame's pixels that measured nothing (0, NaN, inf
    or outside (min_depth_m, max_depth_m]), at most ``max_rays`` of them, evenly spread over the image.

    pose: T_world_camera (4, 4) the frame was fused at. What these rays crossed was looked at without a return:
    empty, or too dark, far or shiny for the sensor; either way another look from there would not help."""
    if not (math.isfinite(range_m) and range_m > 0):
        raise ValueError(f"range_m must be finite and > 0, got {range_m}")
    depth = frame.depth
    missing = ~(np.isfinite(depth) & (depth > min_depth_m) & (depth <= max_depth_m))
    index = np.flatnonzero(missing)
    index = index[:: max(1, math.ceil(len(index) / as_positive_int(max_rays, name="max_rays")))]
    distortion = None if frame.distortion is None else tuple(float(c) for c in frame.distortion)
    x, y, _ = _ray_grid(depth.shape[0], depth.shape[1], tuple(float(k) for k in frame.K.ravel()), 1, distortion)
    rays = np.column_stack([x[index], y[index], np.ones(len(index))])
    rays *= range_m / np.linalg.norm(rays, axis=1, keepdims=True)
    matrix = np.asarray(pose, dtype=np.float64)
    return np.asarray(rays @ matrix[:3, :3].T + matrix[:3, 3])
