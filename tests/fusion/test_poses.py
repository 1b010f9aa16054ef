"""fusion.poses against matrices and quaternions written out by hand, and against scipy's own conversions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.poses import (
    ROTATION_TOLERANCE,
    check_rigid,
    nearest_rotation,
    orthonormalised,
    quaternion_from_rotation,
    rigid_inverse,
    rigid_transform,
    rotation_from_quaternion,
    unit_quaternion,
)
from ingest.errors import FrameError

HALF = math.sqrt(0.5)
# Scalar-last quaternions of quarter and half turns, and their rotation matrices, by hand.
TURNS = [
    ((HALF, 0.0, 0.0, HALF), [[1, 0, 0], [0, 0, -1], [0, 1, 0]]),  # +90 deg about x
    ((0.0, HALF, 0.0, HALF), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]),  # +90 deg about y
    ((0.0, 0.0, HALF, HALF), [[0, -1, 0], [1, 0, 0], [0, 0, 1]]),  # +90 deg about z
    ((0.0, 0.0, -HALF, HALF), [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]),  # -90 deg about z
    ((1.0, 0.0, 0.0, 0.0), [[1, 0, 0], [0, -1, 0], [0, 0, -1]]),  # 180 deg about x
    ((0.0, 0.0, 0.0, 1.0), [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),  # identity
]


@pytest.mark.parametrize(("quaternion", "matrix"), TURNS)
def test_quaternions_of_quarter_turns_give_the_hand_written_matrices(
    quaternion: tuple[float, ...], matrix: list[list[int]]
) -> None:
    np.testing.assert_allclose(rotation_from_quaternion(quaternion), matrix, atol=1e-15)
    # Not unit length: normalised first, the same rotation.
    np.testing.assert_allclose(rotation_from_quaternion(np.multiply(quaternion, 3.7)), matrix, atol=1e-15)
    back = quaternion_from_rotation(np.array(matrix, dtype=np.float64))
    assert np.linalg.norm(back) == pytest.approx(1.0, abs=1e-15)
    assert min(np.abs(back - quaternion).max(), np.abs(back + quaternion).max()) < 1e-15  # q and -q: one rotation


def test_batches_of_quaternions_match_scipy(rng: np.random.Generator) -> None:
    q = rng.normal(size=(50, 4)) * rng.uniform(0.5, 2.0, size=(50, 1))
    rotations = rotation_from_quaternion(q)
    assert rotations.shape == (50, 3, 3)
    np.testing.assert_allclose(rotations, Rotation.from_quat(q).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(unit_quaternion(q, "q"), axis=1), 1.0, atol=1e-15)


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.0, 0.0), (1e-12, 0.0, 0.0, 0.0), (0.0, math.nan, 0.0, 1.0)])
def test_zero_and_non_finite_quaternions_are_refused_with_the_callers_error(bad: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match=r"poses\.txt, line 3: quaternion .* is zero or not finite"):
        rotation_from_quaternion(bad, "poses.txt, line 3")
    with pytest.raises(FrameError, match="zero or not finite"):
        rotation_from_quaternion(np.array([(0.0, 0.0, 0.0, 1.0), bad]), "batch", error=FrameError)
    with pytest.raises(ValueError, match=r"shape \(4,\) or \(N, 4\)"):
        unit_quaternion((0.0, 0.0, 1.0), "q")


def _pose(rotation: object, translation: tuple[float, float, float]) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def test_check_rigid_accepts_poses_rounded_like_seven_scenes_and_refuses_the_rest() -> None:
    quarter = _pose([[0, -1, 0], [1, 0, 0], [0, 0, 1]], (0.5, -1.0, 2.0))
    assert check_rigid(quarter).tolist() == quarter.tolist()
    # KinectFusion poses are orthonormal to ~4e-4: still a pose, used as it is (not snapped).
    rounded = quarter.copy()
    rounded[:3, :3] += np.array([[4e-4, 0, -3e-4], [0, -2e-4, 0], [1e-4, 0, 4e-4]])
    assert np.array_equal(check_rigid(rounded, "frame-000000.pose.txt"), rounded)
    scaled = quarter.copy()
    scaled[:3, :3] *= 1.01  # 2 % off in R R^T
    bottom = quarter.copy()
    bottom[3, 0] = 0.1
    cases: list[tuple[object, str]] = [
        (scaled, r"kitchen: not a rigid transform: .*not a rotation matrix .*tolerance 0\.002"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), r"not a rotation matrix .*det -1"),
        (bottom, r"last row must be 0 0 0 1, got \[0\.1, 0\.0, 0\.0, 1\.0\]"),
        (np.eye(3), r"kitchen: must be a finite \(4, 4\) matrix, got shape \(3, 3\)"),
        (np.full((4, 4), math.nan), "NaN or inf"),
    ]
    for pose, message in cases:
        with pytest.raises(FrameError, match=message):
            check_rigid(pose, "kitchen", error=FrameError)
    assert ROTATION_TOLERANCE == 2e-3


def test_nearest_rotation_is_scipys_nearest_rotation_and_fixes_reflections(rng: np.random.Generator) -> None:
    rotation = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()
    noisy = rotation + 1e-3 * rng.normal(size=(3, 3))
    snapped = nearest_rotation(noisy)
    np.testing.assert_allclose(snapped @ snapped.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(snapped) == pytest.approx(1.0, abs=1e-14)
    # scipy's from_matrix finds the same (Frobenius-) nearest rotation by its quaternion method.
    np.testing.assert_allclose(snapped, Rotation.from_matrix(noisy).as_matrix(), atol=1e-12)
    assert np.linalg.det(nearest_rotation(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)
    pose = orthonormalised(_pose(noisy, (1.0, 2.0, 3.0)) + np.array([[0.0] * 4] * 3 + [[1e-4, 0, 0, 0]]))
    np.testing.assert_allclose(pose[:3, :3], snapped, atol=1e-15)
    assert pose[3].tolist() == [0.0, 0.0, 0.0, 1.0] and pose[:3, 3].tolist() == [1.0, 2.0, 3.0]


def test_rigid_inverse_and_rigid_transform() -> None:
    rotation = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    pose = rigid_transform(rotation, (1.0, 2.0, 3.0))
    assert pose.tolist() == [[0, 0, 1, 1], [0, 1, 0, 2], [-1, 0, 0, 3], [0, 0, 0, 1]]
    # By hand: [R^T, -R^T t] with R^T = [[0 0 -1], [0 1 0], [1 0 0]].
    assert rigid_inverse(pose).tolist() == [[0, 0, -1, 3], [0, 1, 0, -2], [1, 0, 0, -1], [0, 0, 0, 1]]
    with pytest.raises(ValueError, match="transform: not a rigid transform"):
        rigid_inverse(pose * 2.0)
