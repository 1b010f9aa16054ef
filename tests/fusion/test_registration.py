"""Point-to-plane ICP of real 7-Scenes frames against a fused cloud built from the shipped recording."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from fusion import CloudSnapshot, FusedCloud
from fusion.poses import rigid_inverse
from fusion.registration import RegistrationResult, register_frame
from ingest import DepthFrame, frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path

SEQS = (0, 3, 5, 400)


@pytest.fixture(scope="module")
def frames() -> dict[int, DepthFrame]:
    out: dict[int, DepthFrame] = {}
    for frame in open_source("recording", path=sample_path(DEFAULT_RECORDING)):
        if frame.seq in SEQS:
            assert isinstance(frame, DepthFrame) and frame.pose is not None
            out[frame.seq] = frame
    assert sorted(out) == sorted(SEQS)
    return out


@pytest.fixture(scope="module")
def snapshot(frames: dict[int, DepthFrame]) -> CloudSnapshot:
    """Frame seq 0 fused at its recorded pose into 1 cm cells."""
    cloud = FusedCloud(voxel_size=0.01)
    points = frame_to_points(dataclasses.replace(frames[0], pose=None))
    cloud.integrate(points.points, points.covariances, pose=frames[0].pose)
    return cloud.snapshot()


def sensor_points(frame: DepthFrame) -> NDArray[np.float64]:
    return frame_to_points(dataclasses.replace(frame, pose=None)).points


def pose_error(estimate: NDArray[np.float64], truth: NDArray[np.float64]) -> tuple[float, float]:
    """(translation error in metres, rotation error in degrees) between two T_world_sensor."""
    delta = rigid_inverse(truth) @ estimate
    angle = float(np.degrees(np.linalg.norm(Rotation.from_matrix(delta[:3, :3]).as_rotvec())))
    return float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3])), angle


def perturbation(translation_m: float, rotation_deg: float) -> NDArray[np.float64]:
    """A sensor-frame offset: ``translation_m`` along (2, -1.5, 1.5) and ``rotation_deg`` about (0.3, 1, 0.2)."""
    offset = np.eye(4)
    axis = np.array([0.3, 1.0, 0.2])
    offset[:3, :3] = Rotation.from_rotvec(np.radians(rotation_deg) * axis / np.linalg.norm(axis)).as_matrix()
    direction = np.array([2.0, -1.5, 1.5])
    offset[:3, 3] = translation_m * direction / np.linalg.norm(direction)
    return offset


@pytest.mark.parametrize("seq", [3, 5])
def test_a_nearby_frame_is_registered_back_to_its_recorded_pose(
    frames: dict[int, DepthFrame], snapshot: CloudSnapshot, seq: int
) -> None:
    truth = frames[seq].pose
    assert truth is not None
    start = truth @ perturbation(0.03, 2.0)
    assert pose_error(start, truth) == pytest.approx((0.03, 2.0), rel=1e-6)

    result = register_frame(snapshot, sensor_points(frames[seq]), initial_pose=start)

    assert isinstance(result, RegistrationResult)
    assert result.accepted and result.reason == ""
    translation_error, rotation_error = pose_error(result.pose, truth)
    assert translation_error < 0.01 and rotation_error < 0.5
    assert result.fitness > 0.9
    assert 0.003 < result.rmse < 0.0125  # point-to-cell-mean distances of a 1 cm grid; bound 2.5 cm
    assert result.max_correspondence_m == pytest.approx(0.05) and result.max_rmse_m == pytest.approx(0.025)
    assert 10_000 < result.source_points < 40_000  # ~275k pixels on a 2 cm grid
    assert result.target_points == len(snapshot)
    assert not result.pose.flags.writeable
    rigid_inverse(result.pose)  # the returned pose is rigid, so it can be fed back as the next initial pose


def test_a_pair_target_gives_the_snapshots_result(frames: dict[int, DepthFrame], snapshot: CloudSnapshot) -> None:
    truth = frames[3].pose
    assert truth is not None
    points, start = sensor_points(frames[3]), truth @ perturbation(0.03, 2.0)
    pair = register_frame((snapshot.positions, snapshot.normals), points, initial_pose=start, max_correspondence_m=0.05)
    assert pair.accepted
    assert np.allclose(pair.pose, register_frame(snapshot, points, initial_pose=start).pose, atol=1e-9)
    with pytest.raises(ValueError, match="max_correspondence_m"):
        register_frame((snapshot.positions, snapshot.normals), points, initial_pose=start)


def test_a_frame_from_the_far_side_of_the_kitchen_is_rejected_on_fitness(
    frames: dict[int, DepthFrame], snapshot: CloudSnapshot
) -> None:
    # seq 400 shares ~7 % of its points (within 5 cm) with seq 0; start it at seq 0's pose, as tracking would
    assert frames[0].pose is not None
    result = register_frame(snapshot, sensor_points(frames[400]), initial_pose=frames[0].pose)
    assert not result.accepted
    assert result.fitness < 0.3
    assert f"fitness {result.fitness:.3f} < min_fitness 0.300" in result.reason


def test_a_grossly_wrong_initial_pose_is_rejected_without_raising(
    frames: dict[int, DepthFrame], snapshot: CloudSnapshot
) -> None:
    truth = frames[5].pose
    assert truth is not None
    wrong = np.eye(4)
    wrong[:3, :3] = Rotation.from_euler("y", 60, degrees=True).as_matrix()
    wrong[:3, 3] = (0.5, 0.2, 0.3)
    points = sensor_points(frames[5])
    result = register_frame(snapshot, points, initial_pose=truth @ wrong)
    assert not result.accepted and result.fitness < 0.3
    assert "fitness" in result.reason and "min_fitness" in result.reason

    far = truth.copy()
    far[:3, 3] += (20.0, 0.0, 0.0)
    result = register_frame(snapshot, points, initial_pose=far)
    assert not result.accepted and result.target_points == 0
    assert result.fitness == 0.0 and "fitness 0.000" in result.reason and "no target cells" in result.reason
    assert np.array_equal(result.pose, far)


def test_too_few_target_cells_or_source_points_are_rejected(
    frames: dict[int, DepthFrame], snapshot: CloudSnapshot
) -> None:
    pose = frames[0].pose
    assert pose is not None
    points = sensor_points(frames[0])
    result = register_frame(snapshot, points, initial_pose=pose, min_target_points=len(snapshot) + 1)
    assert not result.accepted
    assert f"target has {len(snapshot)} cells (need >= min_target_points {len(snapshot) + 1})" in result.reason

    empty = register_frame(snapshot, np.empty((0, 3)), initial_pose=pose)
    assert not empty.accepted and empty.source_points == 0 and "source points" in empty.reason
    few = register_frame(snapshot, points[:5], initial_pose=pose)
    assert not few.accepted and few.source_points <= 5


def test_bad_input_raises_value_error(frames: dict[int, DepthFrame], snapshot: CloudSnapshot) -> None:
    pose = frames[0].pose
    assert pose is not None
    points = sensor_points(frames[0])[::50]
    with_nan = points.copy()
    with_nan[7, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf in 1 row.*row 7"):
        register_frame(snapshot, with_nan, initial_pose=pose)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        register_frame(snapshot, points[:, :2], initial_pose=pose)
    with pytest.raises(ValueError, match="not a rigid transform"):
        register_frame(snapshot, points, initial_pose=pose * 1.01)
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        register_frame(snapshot, points, initial_pose=pose[:3])
    nan_pose = pose.copy()
    nan_pose[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        register_frame(snapshot, points, initial_pose=nan_pose)
    bad_options: list[tuple[str, Any]] = [
        ("max_correspondence_m", 0.0),
        ("max_rmse_m", -1.0),
        ("min_fitness", 1.5),
        ("max_iterations", 0),
        ("min_target_points", -1),
        ("voxel_downsample_m", float("nan")),
        ("max_iterations", 2.5),
    ]
    for keyword, value in bad_options:
        with pytest.raises(ValueError, match=keyword):
            register_frame(snapshot, points, initial_pose=pose, **{keyword: value})
    with pytest.raises(ValueError, match="positions but"):
        pair = (snapshot.positions, snapshot.normals[:-1])
        register_frame(pair, points, initial_pose=pose, max_correspondence_m=0.05)
    with pytest.raises(ValueError, match="CloudSnapshot"):
        register_frame(snapshot.positions, points, initial_pose=pose)  # type: ignore[arg-type]


def test_rigid_inverse_inverts_and_checks(frames: dict[int, DepthFrame]) -> None:
    pose = frames[5].pose
    assert pose is not None
    assert np.allclose(rigid_inverse(pose) @ pose, np.eye(4), atol=1e-12)
    assert np.allclose(rigid_inverse(pose), np.linalg.inv(pose), atol=1e-12)
    reflection = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="rigid"):
        rigid_inverse(reflection)


def test_importing_the_module_does_not_load_open3d() -> None:
    code = "import sys, fusion.registration; print('open3d' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert out.strip() == "False"
