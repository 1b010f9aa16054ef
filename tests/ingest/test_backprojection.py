"""frame_to_points: geometry, invalid pixels, stride, poses, distortion, the fused kernel vs numpy, and the
points' confidence from the frame's own fits and its DepthAI confidence map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion import grid_fits
from ingest import DepthFrame, FrameError, StereoNoise, StructuredLightNoise, frame_to_points
from ingest.backprojection import map_confidence, pixel_rays
from ingest.noise import ray_aligned_covariances
from tests.utils.geometry import random_rotation

STEREO = StereoNoise(baseline_m=0.075, sigma_disparity_px=0.1)


def make_frame(depth: np.ndarray, *, pose: np.ndarray | None = None, **kwargs: object) -> DepthFrame:
    height, width = depth.shape
    K = np.array([[500.0, 0, width / 2 - 0.5], [0, 510.0, height / 2 + 0.25], [0, 0, 1]])
    options = {"K": K, "pose": pose, "timestamp": 1.5, "seq": 3, "sensor_id": "test", "noise": STEREO, **kwargs}
    return DepthFrame(depth=depth.astype(np.float32), **options)  # type: ignore[arg-type]


def rigid(rng: np.random.Generator) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(rng, 3)
    pose[:3, 3] = rng.normal(size=3)
    return pose


def test_points_project_back_to_their_pixels_and_carry_the_pose(rng: np.random.Generator) -> None:
    depth = rng.uniform(0.3, 5.0, (48, 64))
    pose = rigid(rng)
    frame = make_frame(depth, pose=pose)
    result = frame_to_points(frame)
    assert result.in_world and len(result) == depth.size
    camera = (result.points - pose[:3, 3]) @ pose[:3, :3]
    pixels = camera @ frame.K.T
    u, v = pixels[:, 0] / pixels[:, 2], pixels[:, 1] / pixels[:, 2]
    rows, cols = np.divmod(result.pixels, 64)
    assert np.allclose(u, cols, atol=1e-9) and np.allclose(v, rows, atol=1e-9)
    assert np.allclose(camera[:, 2], frame.depth.ravel()[result.pixels], rtol=1e-6)
    assert np.allclose(result.viewpoint, pose[:3, 3])


def test_fused_kernel_matches_the_numpy_formula(rng: np.random.Generator) -> None:
    depth = rng.uniform(0.3, 5.0, (30, 40))
    pose = rigid(rng)
    frame = make_frame(depth, pose=pose)
    points, covariances = frame_to_points(frame)
    x, y = pixel_rays(height=30, width=40, K=frame.K)
    z = frame.depth.ravel().astype(np.float64)
    camera = np.stack([x.ravel() * z, y.ravel() * z, z], axis=1)
    rays = camera / np.linalg.norm(camera, axis=1, keepdims=True)
    lateral, sigma_z = STEREO.sigmas(depth=z, incidence=None, focal_px=500.0)
    along = sigma_z * np.linalg.norm(camera, axis=1) / z
    expected = ray_aligned_covariances(rays=rays @ pose[:3, :3].T, sigma_lateral=lateral, sigma_axial=along)
    assert np.allclose(points, camera @ pose[:3, :3].T + pose[:3, 3], rtol=1e-12, atol=1e-12)
    assert np.allclose(covariances, expected, rtol=1e-10, atol=1e-20)
    assert np.linalg.eigvalsh(covariances).min() > 0


def test_invalid_pixels_are_dropped_and_counted() -> None:
    depth = np.full((10, 10), 2.0)
    depth[0, :4] = 0.0
    depth[1, :3] = np.inf
    depth[2, :2] = np.nan
    depth[3, 0] = 0.05
    depth[3, 1] = 12.0
    confidence = np.full((10, 10), 200, np.uint8)
    confidence[9, :5] = 10
    frame = make_frame(depth, confidence=confidence)
    result = frame_to_points(frame, min_depth_m=0.1, max_depth_m=10.0, min_confidence=50)
    d = result.dropped
    assert (d.zero, d.saturated, d.nan, d.out_of_range, d.low_confidence) == (4, 3, 2, 2, 5)
    assert len(result) == 100 - d.total == 84
    assert np.all(np.isfinite(result.points))
    assert len(frame_to_points(frame)) == 100 - 4 - 3 - 2  # default range keeps 0.05 m and 12 m


def test_stride_keeps_every_nth_pixel_with_the_same_geometry(rng: np.random.Generator) -> None:
    depth = rng.uniform(0.5, 3.0, (40, 60))
    frame = make_frame(depth)
    full = frame_to_points(frame)
    strided = frame_to_points(frame, stride=3)
    assert len(strided) == 14 * 20
    rows, cols = np.divmod(strided.pixels, 20)
    full_index = rows * 3 * 60 + cols * 3
    assert np.allclose(strided.points, full.points[full_index])
    assert np.allclose(strided.covariances, full.covariances[full_index])
    with pytest.raises(ValueError, match="stride"):
        frame_to_points(frame, stride=0)


def test_distortion_is_undone_before_back_projection() -> None:
    width, height = 64, 48
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    distortion = np.array([-0.2, 0.05, 0.001, -0.002, 0.0])
    x, y = pixel_rays(height=height, width=width, K=K, distortion=distortion)
    k1, k2, p1, p2, k3 = distortion
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    v, u = np.mgrid[0:height, 0:width]
    assert np.allclose(xd * 60 + 32, u, atol=1e-6) and np.allclose(yd * 60 + 24, v, atol=1e-6)


def test_structured_light_incidence_grows_the_sigma_on_slanted_surfaces() -> None:
    width = height = 21
    f = 300.0
    frontal = np.full((height, width), 1.5)
    y_over_z = (np.arange(height)[:, None] - 10) / f
    slanted = np.broadcast_to(1.5 / (1 - math.tan(math.radians(70)) * y_over_z), (height, width))
    K = np.array([[f, 0, 10.0], [0, f, 10.0], [0, 0, 1]])
    noise = StructuredLightNoise()
    sigma = []
    for depth in (frontal, slanted):
        frame = DepthFrame(
            depth=np.ascontiguousarray(depth, np.float32),
            K=K,
            pose=None,
            timestamp=0,
            seq=0,
            sensor_id="t",
            noise=noise,
        )
        _, cov = frame_to_points(frame)
        sigma.append(math.sqrt(cov[10 * width + 10][2, 2]))  # the centre ray is the z axis
    assert sigma[0] == pytest.approx(0.0012 + 0.0019 * 1.1**2, rel=1e-4)
    grazing = math.radians(70) / (math.pi / 2 - math.radians(70))
    assert sigma[1] == pytest.approx(sigma[0] + 0.0001 / math.sqrt(1.5) * grazing**2, rel=1e-3)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"depth": np.zeros((4, 4), np.uint16)}, "float32"),
        ({"K": np.eye(2)}, r"\(3, 3\)"),
        ({"K": np.array([[500.0, 0, 640], [0, 500, 400], [0, 0, 1]])}, "intrinsics do not fit a 64x48 image"),
        ({"pose": np.eye(3)}, "pose"),
        ({"pose": np.diag([1.0, 1, -1, 1])}, "not a rotation"),
        ({"confidence": np.zeros((3, 3), np.uint8)}, "confidence"),
    ],
)
def test_inconsistent_frames_are_rejected(change: dict[str, object], message: str) -> None:
    options: dict[str, object] = {
        "depth": np.ones((48, 64), np.float32),
        "K": np.array([[500.0, 0, 32], [0, 500, 24], [0, 0, 1]]),
        "pose": None,
        "timestamp": 0.0,
        "seq": 9,
        "sensor_id": "cam",
        "noise": STEREO,
        **change,
    }
    with pytest.raises(FrameError, match=message):
        DepthFrame(**options)  # type: ignore[arg-type]


def camera_grid(frame: DepthFrame, stride: int, kept: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The strided frame's camera-frame points (H, W, 3), NaN where a pixel is not kept, and z / (fx / stride)."""
    x, y = pixel_rays(height=frame.depth.shape[0], width=frame.depth.shape[1], K=frame.K)
    x, y = x[::stride, ::stride], y[::stride, ::stride]
    z = frame.depth[::stride, ::stride].astype(np.float64)
    z = np.where(kept.reshape(z.shape), z, np.nan)
    return np.stack([x * z, y * z, z], axis=-1), z * stride / frame.K[0, 0]


@pytest.mark.parametrize("stride", [1, 2])
def test_fit_confidence_is_one_minus_three_lambda_of_the_kept_pixels_window(
    rng: np.random.Generator, stride: int
) -> None:
    height, width = 60, 80
    rows, cols = np.mgrid[0:height, 0:width]
    depth = 1.0 + 0.002 * cols + 0.1 * ((rows - 30) / 30.0) ** 2 + 0.0005 * rng.standard_normal((height, width))
    depth[10:14, 20:30] = 0.0  # a hole: its pixels are nobody's neighbours
    depth[40, 40] = 9.0  # a flying pixel, dropped by max_depth_m
    frame = make_frame(depth, pose=rigid(rng))
    result = frame_to_points(frame, stride=stride, max_depth_m=5.0, fit_radius_px=2, fit_kernel_px=1.5)
    assert result.confidence is not None and result.confidence.shape == (len(result),)
    kept = np.zeros((height // stride) * (width // stride), dtype=bool)
    kept[result.pixels] = True
    points, footprint = camera_grid(frame, stride, kept)
    fits = grid_fits(points, sigma_m=1.5 * np.where(kept.reshape(footprint.shape), footprint, 1.0), radius_px=2)
    expected = 1.0 - 3.0 * fits.variation.ravel()[result.pixels]
    assert np.allclose(result.confidence, expected, atol=1e-6)
    assert 0.0 <= result.confidence.min() and result.confidence.max() <= 1.0
    assert np.ptp(result.confidence) > 0.1
    assert frame_to_points(frame, stride=stride).confidence is None  # no fit asked for
    with pytest.raises(ValueError, match="fit_kernel_px"):
        frame_to_points(frame, fit_radius_px=2, fit_kernel_px=0.0)
    with pytest.raises(ValueError, match="fit_radius_px"):
        frame_to_points(frame, fit_radius_px=0)


def test_the_depthai_confidence_map_scales_the_fit_confidence(rng: np.random.Generator) -> None:
    depth = 1.5 + 0.0005 * rng.standard_normal((40, 50))
    confidence = rng.integers(0, 256, (40, 50)).astype(np.uint8)
    plain = frame_to_points(make_frame(depth), fit_radius_px=2)
    mapped = frame_to_points(make_frame(depth, confidence=confidence), fit_radius_px=2, min_confidence=30)
    assert plain.confidence is not None and mapped.confidence is not None
    kept = confidence.ravel() >= 30
    assert np.array_equal(mapped.pixels, np.flatnonzero(kept))
    # the kept pixels' own fits (over kept neighbours only), times the map's value / 255
    points, footprint = camera_grid(make_frame(depth), 1, kept)
    own = 1.0 - 3.0 * grid_fits(points, sigma_m=2.0 * np.nan_to_num(footprint, nan=1.0)).variation.ravel()[kept]
    assert np.allclose(mapped.confidence, own * confidence.ravel()[kept] / 255.0, atol=1e-6)
    assert np.allclose(map_confidence(np.array([0, 51, 255], dtype=np.uint8)), [0.0, 0.2, 1.0])
