"""Projective frame-to-model tracking: against the synthetic source's exact poses, its failure checks on scenes
that cannot pin a pose down, and the pose covariance against sampled poses."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion import FusedCloud
from fusion.poses import pose_point_covariances, rigid_transform
from fusion.tracking import TrackingResult, predict_pose, render_model, track_depth
from ingest import DepthFrame, frame_to_points, open_source
from ingest.noise import depth_sigmas
from ingest.sources.synthetic import SyntheticSource

pytestmark = pytest.mark.timeout(300)

# 720 frames around the orbit: 0.5 degrees (about 0.7 cm of camera motion) apart, as at 30 frames/s by hand
ORBIT = 720


def source(scene: str) -> SyntheticSource:
    frames = open_source("synthetic", scene=scene, frames=ORBIT, width=640, height=480, focal_px=520.0, seed=1)
    assert isinstance(frames, SyntheticSource)
    return frames


def model_of(frames: list[DepthFrame]) -> FusedCloud:
    """The cells of frames fused at their true poses."""
    cloud = FusedCloud(0.01)
    for frame in frames:
        points = frame_to_points(frame)
        cloud.integrate(points.points, points.covariances, viewpoint=frame.pose[:3, 3])  # type: ignore[index]
    return cloud


def track(frame: DepthFrame, cloud: FusedCloud, predicted: np.ndarray, previous: np.ndarray) -> TrackingResult:
    positions, weights = cloud.cell_means()
    return track_depth(
        frame.depth,
        K=frame.K,
        sigma_m=depth_sigmas(frame.noise, depth=frame.depth, focal_px=float(frame.K[0, 0])),
        model_positions=positions,
        model_weights=weights,
        voxel_size=cloud.voxel_size,
        predicted_pose=predicted,
        previous_pose=previous,
        dt_s=1 / 30,
    )


def pose_error(found: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) between two poses."""
    rotation = Rotation.from_matrix(truth[:3, :3].T @ found[:3, :3])
    return float(np.linalg.norm(found[:3, 3] - truth[:3, 3])), float(np.degrees(rotation.magnitude()))


def test_a_box_corner_is_tracked_to_its_true_pose_from_a_prediction_2_cm_and_2_degrees_off() -> None:
    box = source("box")  # 45 degrees round the orbit the camera sees three faces of the box
    cloud = model_of([box.frame(seq) for seq in (84, 88, 92)])
    frame = box.frame(94)
    truth = frame.pose
    assert truth is not None
    nudge = rigid_transform(Rotation.from_rotvec(np.radians([1.2, -1.0, 1.2])).as_matrix(), [0.012, -0.010, 0.012])
    result = track(frame, cloud, predicted=nudge @ truth, previous=box.poses[92])
    assert result.accepted, result.reason
    translation, rotation = pose_error(result.pose, truth)
    assert translation < 0.001 and rotation < 0.05, (translation, rotation)
    assert result.inlier_ratio > 0.8 and result.normalised_rmse < 1.5 and result.condition > 1e-3
    sigma_t = np.sqrt(np.linalg.eigvalsh(result.covariance[3:, 3:]))
    assert 0 < sigma_t.max() < 0.002  # what the covariance claims is no larger than what was reached


def test_sigmas_given_as_a_function_of_depth_track_as_the_same_sigmas_given_per_pixel() -> None:
    box = source("box")
    cloud = model_of([box.frame(88)])
    frame = box.frame(90)
    positions, weights = cloud.cell_means()
    common: dict[str, Any] = {
        "K": frame.K,
        "model_positions": positions,
        "model_weights": weights,
        "voxel_size": 0.01,
        "predicted_pose": box.poses[88],
        "previous_pose": box.poses[88],
        "dt_s": 1 / 30,
    }
    image = depth_sigmas(frame.noise, depth=frame.depth, focal_px=520.0)
    per_pixel = track_depth(frame.depth, sigma_m=image, **common)
    function = track_depth(frame.depth, sigma_m=lambda z: depth_sigmas(frame.noise, depth=z, focal_px=520.0), **common)
    np.testing.assert_allclose(function.pose, per_pixel.pose, atol=1e-12)
    assert function.inliers == per_pixel.inliers and per_pixel.accepted


def test_a_featureless_plane_is_degenerate_and_its_free_motion_lies_in_the_plane() -> None:
    plane = source("plane")
    cloud = model_of([plane.frame(0)])
    frame = plane.frame(2)
    result = track(frame, cloud, predicted=frame.pose, previous=plane.poses[0])  # type: ignore[arg-type]
    assert not result.accepted and "degenerate geometry" in result.reason, result.reason
    assert result.condition < 1e-4
    # the plate's normal is the world's z: the least constrained translation lies in the plate
    values, vectors = np.linalg.eigh(result.covariance[3:, 3:])
    assert abs(vectors[2, -1]) < 0.1 and values[-1] > 100 * values[0]


def test_two_faces_of_a_box_leave_the_motion_along_their_edge_unconstrained() -> None:
    box = source("box")  # at azimuth 0 the camera sees the top (+z) and the +x face: their edge runs along y
    cloud = model_of([box.frame(0), box.frame(2)])
    frame = box.frame(4)
    result = track(frame, cloud, predicted=frame.pose, previous=box.poses[2])  # type: ignore[arg-type]
    assert not result.accepted and "degenerate geometry" in result.reason, result.reason
    values, vectors = np.linalg.eigh(result.covariance[3:, 3:])
    assert abs(vectors[1, -1]) > 0.95 and values[-1] > 100 * values[1]


def test_pose_point_covariances_match_the_spread_of_points_under_sampled_poses() -> None:
    rng = np.random.default_rng(3)
    root = rng.normal(size=(6, 6)) * np.array([1e-3] * 3 + [2e-3] * 3)[:, None]  # about 0.06 deg and 2 mm
    sigma = root @ root.T
    points = rng.uniform(-2.0, 2.0, size=(4, 3))
    twists = rng.multivariate_normal(np.zeros(6), sigma, size=200_000)
    rotations = Rotation.from_rotvec(twists[:, :3])
    for point, predicted in zip(points, pose_point_covariances(points, sigma), strict=True):
        moved = rotations.apply(point) + twists[:, 3:]  # exp(omega) p + t: each sampled pose applied
        sampled = np.cov(moved.T)
        np.testing.assert_allclose(predicted, sampled, atol=0.02 * np.abs(sampled).max())


def test_render_model_averages_the_cells_of_one_surface_and_hides_those_behind_it() -> None:
    grid = np.stack(np.meshgrid(np.linspace(-0.2, 0.2, 41), np.linspace(-0.2, 0.2, 41)), axis=-1).reshape(-1, 2)
    near = np.column_stack([grid, np.full(len(grid), 1.00)])
    behind = near * 1.01  # the same surface a cell further, on the same rays
    hidden = near * 1.20  # another surface, 20 cm behind
    positions = np.vstack([near, behind, hidden])
    weights = np.concatenate([np.full(len(grid), 1.0), np.full(len(grid), 3.0), np.full(len(grid), 5.0)])
    K = np.array([[50.0, 0, 20.0], [0, 50.0, 20.0], [0, 0, 1]])
    vertices = render_model(
        positions, weights=weights, pose=np.eye(4), K=K, shape=(40, 40), band_m=0.03, fill_holes=False
    )
    z = vertices[:, :, 2]
    seen = z > 0
    assert seen[15:25, 15:25].all()
    np.testing.assert_allclose(z[seen], (1.0 * 1.00 + 3.0 * 1.01) / 4.0, atol=1e-9)


def test_the_motion_prior_repeats_the_last_motion_scaled_by_the_time() -> None:
    before = np.eye(4)
    turn = rigid_transform(Rotation.from_euler("z", 2.0, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
    predicted = predict_pose(turn, before, fraction=1.5)
    assert math.isclose(Rotation.from_matrix(predicted[:3, :3]).as_euler("zyx", degrees=True)[0], 5.0, abs_tol=1e-9)
    step = rigid_transform(np.eye(3), [0.01, 0.0, 0.0])
    np.testing.assert_allclose(predict_pose(step, before, fraction=0.5)[:3, 3], [0.015, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(predict_pose(step, None), step)
    with pytest.raises(ValueError, match="fraction"):
        predict_pose(step, before, fraction=-1.0)


def test_bad_input_names_the_problem() -> None:
    box = source("box")
    frame = box.frame(0)
    sigma = depth_sigmas(frame.noise, depth=frame.depth, focal_px=520.0)
    common = {"K": frame.K, "model_positions": np.zeros((3, 3)), "voxel_size": 0.01, "dt_s": 1 / 30}
    poses = {"predicted_pose": np.eye(4), "previous_pose": np.eye(4)}
    with pytest.raises(ValueError, match="float32"):
        track_depth(frame.depth.astype(np.float64), sigma_m=sigma, **common, **poses)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sigma_m"):
        track_depth(frame.depth, sigma_m=sigma[:10], **common, **poses)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="predicted_pose"):
        track_depth(frame.depth, sigma_m=sigma, **common, predicted_pose=np.ones((4, 4)), previous_pose=np.eye(4))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sigma_m gave"):
        track_depth(frame.depth, sigma_m=lambda z: np.ones(3), **common, **poses)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pose_covariance"):
        FusedCloud(0.01).integrate(np.zeros((1, 3)), np.eye(3)[None] * 1e-6, pose_covariance=-np.eye(6))


def test_a_frame_fused_with_its_pose_uncertainty_weighs_less_where_the_pose_moves_its_points_more() -> None:
    frame = source("box").frame(90)
    points = frame_to_points(frame, stride=4)
    sure, unsure = FusedCloud(0.01, fidelity=True), FusedCloud(0.01, fidelity=True)
    sure.integrate(points.points, points.covariances, viewpoint=frame.pose[:3, 3])  # type: ignore[index]
    # a pose free to turn about the world's z: points far from the axis move most
    sigma = np.diag([0.0, 0.0, np.radians(0.5) ** 2, 0.0, 0.0, 0.0])
    unsure.integrate(points.points, points.covariances, viewpoint=frame.pose[:3, 3], pose_covariance=sigma)  # type: ignore[index]
    a, b = sure.snapshot(), unsure.snapshot()
    np.testing.assert_array_equal(a.keys, b.keys)
    assert (b.fidelity < a.fidelity).all()
    radius = np.linalg.norm(a.positions[:, :2], axis=1)
    loss = a.fidelity / b.fidelity
    far, near = radius > np.quantile(radius, 0.8), radius < np.quantile(radius, 0.2)
    assert np.median(loss[far]) > np.median(loss[near])
    # the fused noise covariance grew by the pose's share, J Sigma J^T, in the plane turned in
    added = b.covariances - a.covariances
    in_plane = added[:, 0, 0] + added[:, 1, 1]
    assert np.all(in_plane > 0) and np.abs(added[:, 2, 2]).max() < 1e-3 * in_plane.max()  # float32 rounding


def test_the_pose_covariance_matches_the_errors_on_frames_with_exact_poses() -> None:
    """Frames of the box tracked against a model fused at the true poses: the squared Mahalanobis distances of the
    translation errors under the reported covariance have the chi^2(3) median (2.37) within a factor of 4 (measured
    5.6; without ``PIXEL_CORRELATION`` it would be 11 times larger). That scale was measured on frames 86-118 of
    seed 1: these are another noise draw, seen from another side of the box."""
    box = open_source("synthetic", scene="box", frames=ORBIT, width=640, height=480, focal_px=520.0, seed=7)
    assert isinstance(box, SyntheticSource)
    distances = []
    for seq in range(200, 248, 4):
        cloud = model_of([box.frame(s) for s in (seq - 6, seq - 4, seq - 2)])
        frame = box.frame(seq)
        result = track(frame, cloud, predicted=box.poses[seq - 2], previous=box.poses[seq - 2])
        assert result.accepted, result.reason
        error = result.pose[:3, 3] - box.poses[seq][:3, 3]
        distances.append(float(error @ np.linalg.solve(result.covariance[3:, 3:], error)))
    assert 2.37 / 4 < np.median(distances) < 2.37 * 4, distances
