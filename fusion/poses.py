"""Rigid poses and quaternions: one rigidity check, one orthonormalisation, one quaternion convention.

Poses are (4, 4) homogeneous transforms [R t; 0 0 0 1] (T_world_sensor: sensor to world coordinates).
Quaternions are scalar-last (qx, qy, qz, qw), as in TUM trajectories, Stanford ``.conf`` files and scipy's
``Rotation``; they are normalised before use, and zero or non-finite ones are refused.

One tolerance for "is a rotation": every entry of R R^T - I within ``ROTATION_TOLERANCE`` (2e-3). Poses read
from files are orthonormal only to the precision they were written with: 7-Scenes' KinectFusion poses to
about 4e-4, TUM's 4-decimal quaternions to about 1e-4. 2e-3 accepts those and still refuses a scaled,
sheared or reflected matrix (a 1 % scale is 2e-2 off). Accepted poses are used as given, not snapped.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

ROTATION_TOLERANCE = 2e-3
# A quaternion shorter than this has no direction to normalise: it is refused as zero.
MIN_QUATERNION_NORM = 1e-9


def check_rigid(pose: ArrayLike, where: str = "pose", *, error: type[ValueError] = ValueError) -> FloatArray:
    """``pose`` as a float64 (4, 4) array if it is a finite rigid transform, else ``error`` naming ``where``.

    Rigid: the rotation block is orthonormal to ``ROTATION_TOLERANCE`` with determinant > 0, and the last row
    is 0 0 0 1. ``error`` lets each layer raise its own type (``ingest`` passes FrameError, DatasetError).
    """
    matrix = np.asarray(pose, dtype=np.float64)
    if matrix.shape != (4, 4):
        raise error(f"{where}: must be a finite (4, 4) matrix, got shape {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise error(f"{where}: must be a finite (4, 4) matrix, got one holding NaN or inf")
    rotation = matrix[:3, :3]
    deviation = float(np.abs(rotation @ rotation.T - np.eye(3)).max())
    determinant = float(np.linalg.det(rotation))
    if deviation > ROTATION_TOLERANCE or determinant <= 0:
        raise error(
            f"{where}: not a rigid transform: the upper-left 3x3 block is not a rotation matrix "
            f"(|R R^T - I| up to {deviation:.2g}, tolerance {ROTATION_TOLERANCE:g}; det {determinant:.4g})"
        )
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0]):
        raise error(f"{where}: not a rigid transform: the last row must be 0 0 0 1, got {matrix[3].tolist()}")
    return matrix


def rigid_transform(rotation: ArrayLike, translation: ArrayLike) -> FloatArray:
    """(4, 4) homogeneous transform from a (3, 3) rotation and a (3,) translation."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def rigid_inverse(transform: ArrayLike) -> FloatArray:
    """Inverse of a rigid (4, 4) transform, [R t; 0 1]^-1 = [R^T -R^T t; 0 1]; ValueError if not rigid."""
    matrix = check_rigid(transform, "transform")
    rotation = matrix[:3, :3]
    return rigid_transform(rotation.T, -rotation.T @ matrix[:3, 3])


def nearest_rotation(matrix: ArrayLike) -> FloatArray:
    """The rotation closest to a (3, 3) matrix in the Frobenius norm: U diag(1, 1, det(U V^T)) V^T of its SVD."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    return np.asarray(u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt)


def orthonormalised(pose: ArrayLike) -> FloatArray:
    """A copy of a (4, 4) pose with its rotation block snapped to ``nearest_rotation`` and last row 0 0 0 1."""
    out = np.array(pose, dtype=np.float64)
    out[:3, :3] = nearest_rotation(out[:3, :3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def unit_quaternion(quaternion: ArrayLike, where: str, *, error: type[ValueError] = ValueError) -> FloatArray:
    """Scalar-last quaternions (4,) or (N, 4) scaled to unit length; ``error`` for a zero or non-finite one."""
    q = np.asarray(quaternion, dtype=np.float64)
    if q.shape[-1:] != (4,) or q.ndim > 2:
        raise error(f"{where}: a quaternion must have shape (4,) or (N, 4) (qx qy qz qw), got {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = ~(np.isfinite(norm) & (norm > MIN_QUATERNION_NORM))[..., 0]
    if bad.any():
        first = q.reshape(-1, 4)[int(np.flatnonzero(bad.reshape(-1))[0])]
        raise error(f"{where}: quaternion {first.tolist()} is zero or not finite")
    return np.asarray(q / norm)


def rotation_from_quaternion(
    quaternion: ArrayLike, where: str = "quaternion", *, error: type[ValueError] = ValueError
) -> FloatArray:
    """Rotation matrices (3, 3) or (N, 3, 3) of scalar-last quaternions (4,) or (N, 4), normalised first."""
    from scipy.spatial.transform import Rotation  # here: scipy.spatial costs a second that frame checks need not

    return np.asarray(Rotation.from_quat(unit_quaternion(quaternion, where, error=error)).as_matrix())


def quaternion_from_rotation(rotation: ArrayLike) -> FloatArray:
    """Unit scalar-last quaternion (4,) of a (3, 3) rotation, taken through ``nearest_rotation`` first."""
    from scipy.spatial.transform import Rotation

    return np.asarray(Rotation.from_matrix(nearest_rotation(rotation)).as_quat())


def pose_point_covariances(points_world: ArrayLike, covariance: ArrayLike, *, name: str = "covariance") -> FloatArray:
    """(N, 3, 3) covariance J Sigma_pose J^T that a pose's uncertainty adds to points (N, 3) in the world frame.

    covariance: (6, 6) of a left perturbation (omega, t) in the world frame; a point p moves by
    omega x p + t = J (omega, t) with J = [-[p]_x, I]. ValueError, naming it ``name``, unless it is finite,
    symmetric and positive semi-definite.
    """
    points = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    sigma = np.asarray(covariance, dtype=np.float64)
    if sigma.shape != (6, 6) or not np.isfinite(sigma).all():
        raise ValueError(f"{name} must be a finite (6, 6) matrix, got shape {sigma.shape}")
    scale = float(np.abs(sigma).max()) or 1.0
    if np.abs(sigma - sigma.T).max() > 1e-9 * scale or np.linalg.eigvalsh(sigma)[0] < -1e-9 * scale:
        raise ValueError(f"{name} must be symmetric positive semi-definite")
    from fusion._tracking import point_covariances_of_pose  # compiled: numpy's 3x6 batched products are slow

    return np.asarray(point_covariances_of_pose(np.ascontiguousarray(points), np.ascontiguousarray(sigma)))


def integrate_gyro(timestamps: ArrayLike, rates: ArrayLike, *, start: float, end: float) -> FloatArray:
    """The rotation (3, 3) R_start_end of a body between ``start`` and ``end`` (seconds) from gyroscope rates
    (N, 3) rad/s about its own axes at ``timestamps`` (N,), increasing: each rate held until the next sample
    (the first one back to ``start``), R = prod exp([w_k dt_k]_x), multiplied on the right (body rates). So
    R_world_body(end) = R_world_body(start) @ R. ValueError when no sample lies at or before ``end``."""
    from scipy.spatial.transform import Rotation

    times = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    omega = np.asarray(rates, dtype=np.float64).reshape(-1, 3)
    if len(times) != len(omega) or not len(times):
        raise ValueError(f"need as many timestamps as rates, at least one: got {len(times)} and {len(omega)}")
    if not end >= start:
        raise ValueError(f"end ({end}) is before start ({start})")
    if times[0] > end:
        raise ValueError(f"no gyroscope sample at or before {end:.6f} s (the first is at {times[0]:.6f} s)")
    # the rate holds from each sample to the next, clipped to [start, end]
    edges = np.clip(np.append(times, np.inf), start, end)
    edges[0] = start
    steps = np.diff(edges)
    used = steps > 0
    rotation = Rotation.identity()
    for rotvec in omega[used] * steps[used, None]:
        rotation = rotation * Rotation.from_rotvec(rotvec)
    return np.asarray(rotation.as_matrix())
