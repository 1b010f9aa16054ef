"""The synthetic source: analytic scenes, orbit cameras, exact ground truth and the simulated sensor noise."""

from __future__ import annotations

import dataclasses
import math
import re
import time
from typing import Any

import numpy as np
import pytest

from ingest.backprojection import frame_to_points, pixel_rays
from ingest.frames import DepthFrame
from ingest.noise import LaserNoise, StereoNoise, StructuredLightNoise
from ingest.sources import open_source
from ingest.sources.synthetic import SCENE_NAMES, Plate, open_synthetic, scene


def _truth_frame(frame: DepthFrame) -> DepthFrame:
    assert frame.ground_truth is not None
    return dataclasses.replace(frame, depth=frame.ground_truth)


def _project(frame: DepthFrame, world_point: np.ndarray) -> tuple[np.ndarray, float]:
    """Pixel (u, v) and depth z of a world point (3,) in a frame."""
    assert frame.pose is not None
    camera = frame.pose[:3, :3].T @ (world_point - frame.pose[:3, 3])
    uv = frame.K[:2, :2] @ (camera[:2] / camera[2]) + frame.K[:2, 2]
    return uv, float(camera[2])


# --- the analytic objects ------------------------------------------------------------------------------------


def test_scene_intersections_and_distances_by_hand() -> None:
    sphere, box, plane, hole = scene("sphere"), scene("box"), scene("plane"), scene("hole")
    origin = np.array([[0.0, 0.0, -1.0]])
    # Non-unit directions: t is in units of their length (the sphere of radius 0.2 is met at z = -0.2).
    assert sphere.intersect(origin, np.array([[0.0, 0.0, 2.0]]))[0] == pytest.approx(0.4)
    assert sphere.intersect(origin, np.array([[0.0, 0.0, -1.0]]))[0] == math.inf
    assert sphere.intersect(origin, np.array([[0.3, 0.0, 1.0]]))[0] == math.inf
    assert box.intersect(origin, np.array([[0.0, 0.0, 1.0]]))[0] == pytest.approx(0.9)
    assert box.intersect(np.array([[-1.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))[0] == pytest.approx(0.8)
    above = np.array([[0.0, 0.0, 1.0]])
    down = np.array([[0.0, 0.0, -1.0]])
    assert plane.intersect(above, down)[0] == pytest.approx(1.0)
    assert hole.intersect(above, down)[0] == math.inf
    assert hole.intersect(np.array([[0.2, 0.0, 1.0]]), down)[0] == pytest.approx(1.0)

    points = np.array([[0.3, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    np.testing.assert_allclose(sphere.distance(points), [0.1, -0.2, 0.3], atol=1e-15)
    np.testing.assert_allclose(box.distance(points), [0.1, -0.1, 0.4], atol=1e-15)
    np.testing.assert_allclose(box.distance(np.array([[0.3, 0.25, 0.0]])), [math.hypot(0.1, 0.1)], atol=1e-15)
    np.testing.assert_allclose(plane.distance(points), [0.05, 0.0, 0.5], atol=1e-15)
    np.testing.assert_allclose(hole.distance(points), [0.05, 0.1, math.hypot(0.5, 0.1)], atol=1e-15)
    np.testing.assert_allclose(box.normal(np.array([[0.2, 0.0, 0.05], [0.0, 0.0, -0.1]])), [[1, 0, 0], [0, 0, -1]])
    with pytest.raises(ValueError, match="hole_radius"):
        Plate(half_size=0.1, hole_radius=0.1)


# --- noise-free frames ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_noise_free_points_lie_on_the_surface(name: str) -> None:
    frames = list(open_synthetic(scene=name, frames=4, noise_free=True, noise="structured_light"))
    truth = scene(name)
    for frame in frames:
        assert frame.ground_truth is not None and np.array_equal(frame.depth, frame.ground_truth)
        assert np.isfinite(frame.depth).all() and (frame.depth >= 0).all()
        assert 0.5 < frame.depth[frame.depth > 0].min() and frame.depth.max() < 1.5
        cloud = frame_to_points(frame)
        assert len(cloud) > 5000
        assert cloud.dropped.total == cloud.dropped.zero  # misses are exactly 0, nothing else is dropped
        assert np.abs(truth.distance(cloud.points)).max() < 1e-6


def test_poses_are_rotations_looking_at_the_object() -> None:
    for name in SCENE_NAMES:
        for frame in open_synthetic(scene=name, frames=5, width=64, height=40, focal_px=40.0):
            assert frame.pose is not None
            rotation, eye = frame.pose[:3, :3], frame.pose[:3, 3]
            np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
            assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)
            np.testing.assert_array_equal(frame.pose[3], [0, 0, 0, 1])
            centre = np.asarray(scene(name).center)
            uv, z = _project(frame, centre)
            assert 0.8 <= z <= 1.2 and 0.8 <= np.linalg.norm(eye - centre) <= 1.2
            np.testing.assert_allclose(uv, frame.K[:2, 2], atol=1e-9)  # the object's centre is in the middle
            assert rotation[2, 1] < 0  # OpenCV: image y points down, so the world's up (+z) points up the image


def test_the_hole_scene_has_a_hole() -> None:
    hole = scene("hole")
    assert isinstance(hole, Plate)
    for with_hole, without in zip(
        open_synthetic(scene="hole", frames=3, noise_free=True),
        open_synthetic(scene="plane", frames=3, noise_free=True),
        strict=True,
    ):
        cloud = frame_to_points(with_hole)
        radius = np.linalg.norm(cloud.points[:, :2] - np.asarray(hole.center)[:2], axis=1)
        assert radius.min() >= hole.hole_radius - 1e-6
        assert np.count_nonzero(radius < hole.hole_radius + 0.005) > 50  # the hole's rim is seen
        # The pixel that looks at the hole's centre sees through it; on the plain plate it sees the plate.
        (u, v), _ = _project(with_hole, np.asarray(hole.center))
        assert with_hole.depth[round(v), round(u)] == 0.0
        assert without.depth[round(v), round(u)] > 0.5
        assert np.count_nonzero(with_hole.depth) < np.count_nonzero(without.depth)


# --- seeded noise --------------------------------------------------------------------------------------------


def test_same_seed_same_depth_other_seed_other_depth() -> None:
    first = list(open_synthetic(scene="sphere", frames=2, seed=7))
    again = list(open_synthetic(scene="sphere", frames=2, seed=7))
    other = list(open_synthetic(scene="sphere", frames=2, seed=8))
    source = open_synthetic(scene="sphere", frames=2, seed=7)
    twice = list(source) + list(source)
    for k in range(2):
        assert np.array_equal(first[k].depth, again[k].depth)
        assert np.array_equal(first[k].depth, twice[k].depth) and np.array_equal(first[k].depth, twice[k + 2].depth)
        assert np.array_equal(first[k].depth, source.frame(k).depth)
        assert np.array_equal(first[k].ground_truth, other[k].ground_truth)  # type: ignore[arg-type]
        hit = first[k].depth > 0
        assert np.mean(np.abs(first[k].depth[hit] - other[k].depth[hit])) > 1e-3
    assert not np.array_equal(first[0].depth, first[1].depth)


def _residuals(frames: list[DepthFrame]) -> tuple[np.ndarray, np.ndarray]:
    """True depth and noisy minus true depth, (N,) each, over the pixels that see the object."""
    truth = np.concatenate([frame.ground_truth.ravel() for frame in frames])  # type: ignore[union-attr]
    measured = np.concatenate([frame.depth.ravel() for frame in frames])
    hit = truth > 0
    return truth[hit].astype(np.float64), measured[hit].astype(np.float64) - truth[hit]


@pytest.mark.parametrize(
    "noise",
    ["stereo", StereoNoise(baseline_m=0.05, sigma_disparity_px=0.25)],
    ids=["default", "custom"],
)
def test_stereo_noise_follows_z_squared(noise: str | StereoNoise) -> None:
    frames = list(open_synthetic(scene="plane", frames=4, noise=noise, seed=3))
    model = frames[0].noise
    assert isinstance(model, StereoNoise)
    if noise == "stereo":
        assert model == StereoNoise.from_stereo_settings(baseline_m=0.075, subpixel=True, fractional_bits=3)
    else:
        assert model is noise
    focal = frames[0].K[0, 0]
    z, error = _residuals(frames)
    assert np.count_nonzero(error) > 0.99 * len(error)  # every pixel is perturbed (a few round back in float32)
    for z0 in (0.9, 1.0, 1.1):
        band = np.abs(z - z0) < 0.01
        assert np.count_nonzero(band) > 2000
        expected = z0**2 * model.sigma_disparity_px / (focal * model.baseline_m)
        assert np.std(error[band]) == pytest.approx(expected, rel=0.05)
        assert abs(np.mean(error[band])) < 0.2 * expected


def test_stereo_drops_non_positive_disparities() -> None:
    frame = next(
        iter(open_synthetic(scene="plane", frames=1, noise=StereoNoise(baseline_m=0.075, sigma_disparity_px=40)))
    )
    assert frame.ground_truth is not None
    seen = frame.ground_truth > 0
    assert np.isfinite(frame.depth).all() and (frame.depth >= 0).all()
    dropped = np.count_nonzero(seen & (frame.depth == 0)) / np.count_nonzero(seen)
    assert 0.1 < dropped < 0.4  # d = f b / z = 30 px at 1 m: P(d + 40 N <= 0) is about 0.23
    assert not np.any(~seen & (frame.depth != 0))


def test_structured_light_noise_follows_nguyen() -> None:
    frames = list(open_synthetic(scene="sphere", frames=4, noise="structured_light", seed=5))
    model = frames[0].noise
    assert model == StructuredLightNoise()
    sphere = scene("sphere")
    angles, truths, errors = [], [], []
    for frame in frames:
        cloud = frame_to_points(_truth_frame(frame))
        assert cloud.pixels is not None
        rays = cloud.points - cloud.viewpoint
        cosine = np.abs(np.einsum("ij,ij->i", sphere.normal(cloud.points), rays)) / np.linalg.norm(rays, axis=1)
        angles.append(np.arccos(np.minimum(cosine, 1.0)))
        truth = frame.ground_truth.ravel()[cloud.pixels].astype(np.float64)  # type: ignore[union-attr]
        truths.append(truth)
        errors.append(frame.depth.ravel()[cloud.pixels] - truth)
    theta, z, error = np.concatenate(angles), np.concatenate(truths), np.concatenate(errors)
    _, sigma = model.sigmas(depth=z, incidence=theta, focal_px=float(frames[0].K[0, 0]))
    predicted = []
    for low, high in ((0, 30), (30, 55), (55, 70), (70, 80)):
        in_bin = (theta >= math.radians(low)) & (theta < math.radians(high))
        assert np.count_nonzero(in_bin) > 2000
        rms_sigma = math.sqrt(np.mean(sigma[in_bin] ** 2))
        assert np.std(error[in_bin]) == pytest.approx(rms_sigma, rel=0.10)
        predicted.append(rms_sigma)
    assert predicted[-1] > 1.5 * predicted[0]  # the angle term matters: ignoring it would fail the last bin


def test_laser_noise_is_along_the_ray() -> None:
    frames = list(open_synthetic(scene="plane", frames=2, noise="laser", seed=1))
    model = frames[0].noise
    assert model == LaserNoise(sigma_axial_m=0.0002, sigma_lateral_m=0.00025)
    x, y = pixel_rays(height=400, width=640, K=frames[0].K)
    range_over_z = np.sqrt(1 + x * x + y * y)
    along = np.concatenate(
        [((frame.depth - frame.ground_truth) * range_over_z)[frame.ground_truth > 0] for frame in frames]  # type: ignore[operator]
    )
    assert np.std(along) == pytest.approx(0.0002, rel=0.05)


# --- the source ----------------------------------------------------------------------------------------------


def test_open_source_yields_the_frames() -> None:
    source = open_source("synthetic", scene="box", frames=3)
    frames = list(source)
    assert len(frames) == 3
    for seq, frame in enumerate(frames):
        assert isinstance(frame, DepthFrame)
        assert frame.depth.shape == (400, 640) and frame.depth.dtype == np.float32
        np.testing.assert_array_equal(frame.K, [[400, 0, 320], [0, 400, 200], [0, 0, 1]])
        assert frame.pose is not None and frame.pose.shape == (4, 4)
        assert frame.seq == seq and frame.timestamp == pytest.approx(seq / 30.0)
        assert frame.sensor_id == "synthetic-box"
        assert isinstance(frame.noise, StereoNoise)
        assert frame.ground_truth is not None and frame.ground_truth.shape == frame.depth.shape
        assert np.count_nonzero(frame.depth) > 5000
    assert not np.array_equal(frames[0].pose, frames[1].pose)


def test_custom_size_and_rate() -> None:
    frame = next(iter(open_synthetic(scene="sphere", frames=1, width=160, height=100, focal_px=100.0, fps=10.0)))
    assert frame.depth.shape == (100, 160)
    np.testing.assert_array_equal(frame.K, [[100, 0, 80], [0, 100, 50], [0, 0, 1]])
    assert np.count_nonzero(frame.depth) > 500


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"scene": "torus"}, "'torus'; known: plane, sphere, box, hole"),
        ({"noise": "sonar"}, "'sonar'; known: stereo, structured_light, laser"),
        ({"noise": 3}, "known: stereo, structured_light, laser"),
        ({"frames": 0}, "frames must be a positive integer"),
        ({"frames": 2.5}, "frames must be a positive integer"),
        ({"frames": 15481927547162}, "frames must be at most 100000, got 15481927547162"),  # once a 500 over HTTP
        ({"width": 0}, "width must be a positive integer"),
        ({"height": -4}, "height must be a positive integer"),
        ({"focal_px": 0.0}, "focal_px must be a positive"),
        ({"fps": math.nan}, "fps must be a positive"),
        ({"seed": -1}, "seed must be a non-negative integer"),
        ({"scenes": "box"}, "source 'synthetic'"),
    ],
)
def test_bad_options_raise_value_errors(options: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        open_source("synthetic", **options)


def test_a_frame_renders_fast() -> None:
    source = open_synthetic(scene="box", frames=1)
    best = math.inf
    for _ in range(5):
        start = time.perf_counter()
        source.frame(0)
        best = min(best, time.perf_counter() - start)
    assert best < 0.1
