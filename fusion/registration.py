"""Frame-to-model registration: point-to-plane ICP of a frame's sensor-frame points against the fused cloud.

The target is the fused cloud's cells (positions and their normals facing the sensors, as in a
``CloudSnapshot``); the source is the frame's points in its sensor frame, initialised at a guess of
T_world_sensor (typically the previous frame's pose). Open3D's ``registration_icp`` with
``TransformationEstimationPointToPlane`` does the work; open3d is imported only when ``register_frame`` runs,
so ``import fusion`` stays free of it.

A registration that does not fit (too little overlap, a wrong initial guess, too few cells to register
against) is not an error: it comes back with ``accepted=False`` and a reason. Only bad input raises
ValueError.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion._validation import (
    as_fraction,
    as_non_negative_float,
    as_non_negative_int,
    as_points,
    as_positive_float,
    as_positive_int,
)
from fusion.fused_cloud import CloudSnapshot
from fusion.poses import check_rigid, orthonormalised, rigid_transform

FloatArray = NDArray[np.float64]

# Defaults, relative to the target's voxel size (1 cm cells: 5 cm correspondences, 2 cm source grid, 2.5 cm rmse).
CORRESPONDENCE_VOXELS = 5.0
DOWNSAMPLE_PER_CORRESPONDENCE = 0.4
RMSE_PER_CORRESPONDENCE = 0.5
# Target cells farther than this many correspondence distances outside the box of the frame's points at the
# initial pose are left out before the KD-tree: they can only matter if ICP moves the frame by more than
# 4 correspondence distances, far beyond the initial error of frame-to-frame tracking.
CROP_MARGIN_PER_CORRESPONDENCE = 5.0
MIN_SOURCE_POINTS = 10


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """The outcome of one ``register_frame``.

    pose: (4, 4) T_world_sensor found by ICP (read-only); when the registration was rejected before ICP ran
        (too few target cells or source points) it is the initial pose. Use it only when ``accepted``.
    fitness: inlier correspondences (within max_correspondence_m) / source points after downsampling, in [0, 1].
    rmse: root mean square point-to-point distance of the inlier correspondences, metres (0 when none).
    accepted: fitness >= min_fitness, rmse <= max_rmse_m and enough target cells and source points.
    reason: "" when accepted, else every bound that failed, with the measured values.
    source_points: source points after downsampling. target_points: target cells given to ICP (after the crop).
    max_correspondence_m, max_rmse_m: the bounds applied (defaults resolved). seconds: wall time.
    """

    pose: FloatArray
    fitness: float
    rmse: float
    accepted: bool
    reason: str
    source_points: int
    target_points: int
    max_correspondence_m: float
    max_rmse_m: float
    seconds: float


def register_frame(
    target: CloudSnapshot | tuple[ArrayLike, ArrayLike],
    points_sensor: ArrayLike,
    *,
    initial_pose: ArrayLike,
    max_correspondence_m: float | None = None,
    min_fitness: float = 0.3,
    max_rmse_m: float | None = None,
    max_iterations: int = 30,
    min_target_points: int = 1000,
    voxel_downsample_m: float | None = None,
) -> RegistrationResult:
    """Point-to-plane ICP of one frame against the fused cloud, from ``initial_pose``.

    target: a ``CloudSnapshot`` (positions (M, 3), normals (M, 3)), or a (positions, normals) pair, in which
        case ``max_correspondence_m`` must be given. Cells whose normal is not about unit length are skipped.
    points_sensor: (N, 3) the frame's points in its sensor frame (e.g. ``frame_to_points`` of the frame with
        ``pose=None``). initial_pose: (4, 4) rigid T_world_sensor guess, typically the previous frame's pose.
    max_correspondence_m: correspondence distance; default 5 voxels of the snapshot (5 cm at 1 cm cells).
    max_rmse_m: acceptance bound on the inlier rmse; default max_correspondence_m / 2.
    voxel_downsample_m: the source is reduced to one point (the mean) per cube of this edge with Open3D's
        ``voxel_down_sample``; default 0.4 * max_correspondence_m (2 voxels, 2 cm at 1 cm cells); 0 keeps every
        point. min_target_points: fewest cells the target must have (a smaller map is not registered against).

    Target cells farther than 5 * max_correspondence_m outside the bounding box of the source at the initial
    pose are left out before ICP: they only cost KD-tree time (none left: rejected with fitness 0). ICP stops
    after ``max_iterations`` or when the relative change of fitness and rmse falls below 1e-6 (Open3D's
    criteria). Never raises for a registration that fails: see ``RegistrationResult.accepted`` and ``reason``.
    """
    start = time.perf_counter()
    positions, normals, voxel_size = _target_arrays(target)
    source = _finite_array(points_sensor, "points_sensor")
    given = check_rigid(initial_pose, "initial_pose")
    rotation, translation = given[:3, :3], given[:3, 3]
    initial = rigid_transform(rotation, translation)

    if max_correspondence_m is None:
        if voxel_size is None:
            raise ValueError("a (positions, normals) target has no voxel size: give max_correspondence_m")
        max_correspondence_m = CORRESPONDENCE_VOXELS * voxel_size
    max_correspondence = as_positive_float(max_correspondence_m, name="max_correspondence_m")
    rmse_bound = RMSE_PER_CORRESPONDENCE * max_correspondence if max_rmse_m is None else max_rmse_m
    max_rmse = as_positive_float(rmse_bound, name="max_rmse_m")
    downsample = as_non_negative_float(
        DOWNSAMPLE_PER_CORRESPONDENCE * max_correspondence if voxel_downsample_m is None else voxel_downsample_m,
        name="voxel_downsample_m",
    )
    fitness_bound = as_fraction(min_fitness, name="min_fitness")
    iterations = as_positive_int(max_iterations, name="max_iterations")
    target_bound = as_non_negative_int(min_target_points, name="min_target_points")

    import open3d as o3d  # lazily: fusion's top level must not load open3d

    registration = o3d.pipelines.registration
    source_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    if downsample > 0 and len(source):
        source_cloud = source_cloud.voxel_down_sample(downsample)
    n_source = len(source_cloud.points)

    def rejected(reason: str, n_target: int) -> RegistrationResult:
        return _result(initial, 0.0, 0.0, reason, n_source, n_target, max_correspondence, max_rmse, start)

    if n_source < MIN_SOURCE_POINTS:
        return rejected(f"only {n_source} source points after downsampling (need >= {MIN_SOURCE_POINTS})", 0)
    if len(positions) < target_bound:
        return rejected(f"the target has {len(positions)} cells (need >= min_target_points {target_bound})", 0)

    world = np.asarray(source_cloud.points) @ rotation.T + translation
    margin = CROP_MARGIN_PER_CORRESPONDENCE * max_correspondence
    keep = np.all((positions >= world.min(axis=0) - margin) & (positions <= world.max(axis=0) + margin), axis=1)
    n_target = int(np.count_nonzero(keep))
    if n_target == 0:
        return rejected(
            f"fitness 0.000 (min_fitness {fitness_bound:.3f}): no target cells lie within {margin:.3f} m of the "
            "frame's bounding box at the initial pose",
            0,
        )
    target_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(positions[keep]))
    target_cloud.normals = o3d.utility.Vector3dVector(normals[keep])

    icp = registration.registration_icp(
        source_cloud,
        target_cloud,
        max_correspondence,
        initial,
        registration.TransformationEstimationPointToPlane(),
        registration.ICPConvergenceCriteria(max_iteration=iterations),
    )
    fitness, rmse = float(icp.fitness), float(icp.inlier_rmse)
    # Snapped to a rotation so that it passes rigid checks when fed back as the next initial pose.
    pose = np.array(icp.transformation, dtype=np.float64)
    if np.isfinite(pose).all():
        pose = orthonormalised(pose)
    failures = []
    if not fitness >= fitness_bound:
        failures.append(f"fitness {fitness:.3f} < min_fitness {fitness_bound:.3f}")
    if not rmse <= max_rmse:
        failures.append(f"rmse {rmse:.4f} m > max_rmse_m {max_rmse:.4f} m")
    if not np.isfinite(pose).all():
        failures.append("ICP returned a non-finite pose")
        pose = initial
    return _result(pose, fitness, rmse, "; ".join(failures), n_source, n_target, max_correspondence, max_rmse, start)


def _result(
    pose: FloatArray,
    fitness: float,
    rmse: float,
    reason: str,
    n_source: int,
    n_target: int,
    max_correspondence: float,
    max_rmse: float,
    start: float,
) -> RegistrationResult:
    pose = np.array(pose, dtype=np.float64)
    pose.setflags(write=False)
    return RegistrationResult(
        pose=pose,
        fitness=fitness,
        rmse=rmse,
        accepted=reason == "",
        reason=reason,
        source_points=n_source,
        target_points=n_target,
        max_correspondence_m=max_correspondence,
        max_rmse_m=max_rmse,
        seconds=time.perf_counter() - start,
    )


def _target_arrays(target: Any) -> tuple[FloatArray, FloatArray, float | None]:
    """(positions (M, 3), unit normals (M, 3), voxel size or None) of a snapshot or a (positions, normals) pair;
    cells without a unit normal are dropped."""
    if isinstance(target, CloudSnapshot):
        raw_positions, raw_normals, voxel_size = target.positions, target.normals, float(target.voxel_size)
    elif isinstance(target, tuple | list) and len(target) == 2:
        (raw_positions, raw_normals), voxel_size = target, None
    else:
        raise ValueError(f"target must be a CloudSnapshot or a (positions, normals) pair, got {type(target).__name__}")
    positions = _finite_array(raw_positions, "target positions")
    normals = _finite_array(raw_normals, "target normals")
    if len(normals) != len(positions):
        raise ValueError(f"target has {len(positions)} positions but {len(normals)} normals")
    unit = np.abs(np.einsum("ij,ij->i", normals, normals) - 1.0) < 1e-3
    if not unit.all():
        positions, normals = positions[unit], normals[unit]
    return positions, normals, voxel_size


def _finite_array(values: ArrayLike, name: str) -> FloatArray:
    """A new C-contiguous float64 (N, 3) array (Open3D needs writable memory), or ValueError naming it."""
    return as_points(values, name=name, min_count=0, dim=3).copy()
