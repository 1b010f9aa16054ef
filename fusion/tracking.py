"""Tracking a depth camera without poses: projective point-to-plane ICP of a depth image against the fused model.

The model (the fused cells' positions, world frame) is rendered from the predicted pose (``predict_pose``: the
last motion repeated, or a gyroscope's rotation) into a vertex map, with normals from its central differences, as
KinectFusion (Newcombe et al. 2011) renders its TSDF. Each pixel of the depth image is associated with the
model pixel it projects onto (no search, no KD-tree), coarse to fine on an image pyramid (strides 8, 4, 2
by default), and the pose is found by Gauss-Newton on the point-to-plane residuals r = n . (T v - q), each
weighted by the sensor's noise (1 / sigma^2, Huber beyond 2 sigma). The kernels are compiled
(``fusion._tracking``).

A frame is accepted only when every check holds, so that a frame the model cannot pin down is never fused:
the share of its pixels that found the model (``min_inlier_ratio``), its residuals against the expected sensor
noise (``max_normalised_rmse``: the rms of r / sigma), the conditioning of the normal equations
(``min_condition``: a plane or a corridor leaves some motion unconstrained), agreement with the motion prior
(``max_prior_deviation_*``), a bound on speed (``max_speed_*``) and, when asked (relocalising), the converse:
how much of the model's view from the pose the frame explains (``min_model_coverage``).

The pose's 6x6 covariance (rotation first, then translation, of a left perturbation in the world frame) is
the inverse of the information matrix H of the final step, scaled by the residuals' chi^2 per degree of freedom
when that exceeds 1 and by ``PIXEL_CORRELATION`` (pixels are not independent; calibrated on synthetic truth);
``fusion.poses.pose_point_covariances`` turns it into each point's J Sigma_pose J^T.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion import _tracking
from fusion._validation import as_points, as_positive_float
from fusion.poses import check_rigid, orthonormalised, rigid_inverse

FloatArray = NDArray[np.float64]

STRIDES = (8, 4, 2)
ITERATIONS = (10, 6, 4)
MAX_DISTANCE_M = (0.20, 0.10, 0.05)
MIN_NORMAL_COSINE = 0.6  # about 53 degrees between the frame's and the model's normals
HUBER_SIGMAS = 2.0
SIGMA_FLOOR_M = 0.001  # the model's own error: its cells are means of many observations
MIN_DEPTH_M = 0.05
# H^-1 treats every pixel as an independent measurement; neighbouring pixels share model cells and sensor
# errors. Measured on synthetic frames with exact poses (tests/fusion/test_tracking.py's box, against a model at
# the true poses): the median squared Mahalanobis distance of the translation error was 26 for 3 degrees of
# freedom (2.4 expected), so the variances are scaled by 11.
PIXEL_CORRELATION = 11.0
MIN_LEVEL_INLIERS = 30  # fewer pairs than this at a level: no step there
MAX_STEP_RAD = math.radians(10.0)
RENDER_BAND_VOXELS = 3.0  # a noisy surface spans a few cells along a ray: the rendering averages them


@dataclass(frozen=True)
class TrackingBounds:
    """What a tracked frame must satisfy to be fused (see the module's docstring).

    min_inlier_ratio: inliers / valid pixels at the finest level. max_normalised_rmse: rms of r / sigma over the
    inliers. min_condition: smallest / largest eigenvalue of H with rotations in metres at the median depth
    (measured, tests/fusion/test_tracking.py's scenes: a plane 6e-5, two faces of a box 6e-4, a third face at a
    grazing 10 degrees 9e-4, three faces 1.7-2.4e-3, the 7-Scenes kitchen 6e-3 to 2e-2).
    max_speed_m_s, max_speed_deg_s: camera motion since the previous frame per second. max_prior_deviation_m,
    max_prior_deviation_deg: how far the pose may end from the constant-velocity prediction.
    min_model_coverage: the share of the model's pixels, rendered from the pose found, that the frame explains
    (measured within the last level's distance bound, or nearer: an occluder); 0 (the default) skips the
    rendering. The other checks ask whether the model explains the frame; this one asks the converse, which
    tells a wrong pose apart where the frame shows only part of a repeated shape (a corner of a box fits any of
    its corners). Measured: 0.97 for tracked synthetic frames, 0.78 for a box corner relocalised onto another,
    0.80-0.95 along the 7-Scenes kitchen.
    """

    min_inlier_ratio: float = 0.4
    max_normalised_rmse: float = 3.0
    min_condition: float = 1e-3
    max_speed_m_s: float = 1.5
    max_speed_deg_s: float = 180.0
    max_prior_deviation_m: float = 0.15
    max_prior_deviation_deg: float = 20.0
    min_model_coverage: float = 0.0


@dataclass(frozen=True, eq=False)
class TrackingResult:
    """The outcome of one ``track_depth``.

    pose: (4, 4) T_world_camera found (read-only; use it only when ``accepted``). covariance: (6, 6) of a left
    perturbation (omega rad, t m) in the world frame. inlier_ratio, rmse_m (of the point-to-plane residuals),
    normalised_rmse (of r / sigma), condition, speed_m_s, speed_deg_s, prior_deviation_m, prior_deviation_deg:
    the measures the bounds apply to. inliers, pixels: inlier and valid pixels at the finest level.
    model_coverage: see ``TrackingBounds`` (NaN when not measured).
    accepted: every bound held; reason: "" or each failed bound with its measured value. seconds: wall time.
    """

    pose: FloatArray
    covariance: FloatArray
    inlier_ratio: float
    rmse_m: float
    normalised_rmse: float
    condition: float
    speed_m_s: float
    speed_deg_s: float
    prior_deviation_m: float
    prior_deviation_deg: float
    inliers: int
    pixels: int
    model_coverage: float
    accepted: bool
    reason: str
    seconds: float


def predict_pose(previous: ArrayLike, before_previous: ArrayLike | None, *, fraction: float = 1.0) -> FloatArray:
    """The constant-velocity prior (4, 4): the motion from ``before_previous`` to ``previous`` (in the camera
    frame) applied again, scaled by ``fraction`` (the time since ``previous`` over the time between the two; the
    rotation by its angle, about the same axis); ``previous`` itself when there is no earlier pose."""
    last = check_rigid(previous, "previous")
    if before_previous is None:
        return last.copy()
    if not (math.isfinite(fraction) and fraction >= 0):
        raise ValueError(f"fraction must be finite and >= 0, got {fraction}")
    from scipy.spatial.transform import Rotation

    motion = rigid_inverse(check_rigid(before_previous, "before_previous")) @ last
    scaled = np.eye(4)
    scaled[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(motion[:3, :3]).as_rotvec() * fraction).as_matrix()
    scaled[:3, 3] = motion[:3, 3] * fraction
    return orthonormalised(last @ scaled)


def render_model(
    positions: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    pose: ArrayLike,
    K: ArrayLike,
    shape: tuple[int, int],
    band_m: float,
    fill_holes: bool = True,
) -> FloatArray:
    """(H, W, 3) camera-frame vertex map of world points (M, 3) seen from T_world_camera ``pose`` with
    intrinsics K (3, 3): each pixel the mean of the points projected onto it (weighted by ``weights`` (M,),
    default equal) no more than ``band_m`` behind the nearest of them (z = 0: none). ``fill_holes`` gives an
    empty pixel the nearest of its 8 neighbours, which closes the gaps a grid of cells leaves between pixels."""
    points, cell_weights = _model_arrays(positions, weights)
    return _render(points, cell_weights, pose=check_rigid(pose, "pose"), K=np.asarray(K, dtype=np.float64),
                   shape=shape, band_m=band_m, fill_holes=fill_holes)  # fmt: skip


def _model_arrays(positions: ArrayLike, weights: ArrayLike | None) -> tuple[FloatArray, FloatArray]:
    """(positions (M, 3), weights (M,)) as contiguous float64, checked (weights finite, > 0; default 1)."""
    points = as_points(positions, name="model positions", min_count=0, dim=3)
    cell_weights = np.ones(len(points)) if weights is None else np.ascontiguousarray(weights, dtype=np.float64)
    if cell_weights.shape != (len(points),) or not (np.isfinite(cell_weights).all() and (cell_weights > 0).all()):
        raise ValueError(f"model weights must be ({len(points)},), finite and > 0")
    return points, cell_weights


def _render(
    points: FloatArray,
    cell_weights: FloatArray,
    *,
    pose: FloatArray,
    K: FloatArray,
    shape: tuple[int, int],
    band_m: float,
    fill_holes: bool,
) -> FloatArray:
    """``render_model`` of checked arrays."""
    camera = rigid_inverse(pose)
    matrix = K
    height, width = shape
    vertices = _tracking.render_points(
        np.ascontiguousarray(points),
        np.ascontiguousarray(cell_weights),
        np.ascontiguousarray(camera[:3, :3]),
        np.ascontiguousarray(camera[:3, 3]),
        float(matrix[0, 0]),
        float(matrix[1, 1]),
        float(matrix[0, 2]),
        float(matrix[1, 2]),
        int(height),
        int(width),
        MIN_DEPTH_M,
        float(band_m),
    )
    return _fill_holes(vertices) if fill_holes else vertices


def track_depth(
    depth: NDArray[np.float32],
    *,
    K: ArrayLike,
    sigma_m: NDArray[np.float32] | Callable[[NDArray[np.float32]], ArrayLike],
    model_positions: ArrayLike,
    model_weights: ArrayLike | None = None,
    voxel_size: float,
    predicted_pose: ArrayLike,
    previous_pose: ArrayLike,
    dt_s: float,
    bounds: TrackingBounds | None = None,
    strides: tuple[int, ...] = STRIDES,
    iterations: tuple[int, ...] = ITERATIONS,
    max_distance_m: tuple[float, ...] = MAX_DISTANCE_M,
) -> TrackingResult:
    """Track one depth image (H, W) float32 metres (0 or non-finite: no measurement) against the model.

    K: (3, 3) intrinsics. sigma_m: (H, W) the sensor's expected depth sigma at each pixel (metres), or a
    function of a depth array giving its sigmas (called on the pixels read only: every gcd(strides)-th).
    model_positions: (M, 3) world positions of the fused cells, model_weights: (M,) their fidelity weights
    (default equal); voxel_size: their cell edge (the model is rendered at the finest stride whose pixels are no
    smaller than a cell at the frame's median depth, each pixel the mean of the cells within
    ``RENDER_BAND_VOXELS`` cells behind the nearest).
    predicted_pose: (4, 4) the prior (``predict_pose``), where the model is rendered from and ICP starts.
    previous_pose: (4, 4) the last fused frame's pose, for the speed bound; dt_s: seconds since it.
    strides, iterations, max_distance_m: one entry per pyramid level, coarse to fine.
    Never raises for a frame that does not track: see ``TrackingResult.accepted`` and ``reason``.
    """
    start = time.perf_counter()
    bounds = bounds or TrackingBounds()
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.dtype != np.float32:
        raise ValueError(f"depth must be a float32 (H, W) array, got {depth.dtype} {depth.shape}")
    if not callable(sigma_m) and np.shape(sigma_m) != depth.shape:
        raise ValueError(f"sigma_m {np.shape(sigma_m)} must match depth {depth.shape}")
    if not len(strides) == len(iterations) == len(max_distance_m) or not strides:
        raise ValueError("strides, iterations and max_distance_m need one entry per level, at least one level")
    matrix = np.asarray(K, dtype=np.float64)
    if matrix.shape != (3, 3) or not np.isfinite(matrix).all() or not (matrix[0, 0] > 0 and matrix[1, 1] > 0):
        raise ValueError(f"K must be a finite (3, 3) pinhole matrix, got {matrix.tolist()}")
    voxel = as_positive_float(voxel_size, name="voxel_size")
    dt = as_positive_float(dt_s, name="dt_s")
    predicted = check_rigid(predicted_pose, "predicted_pose")
    previous = check_rigid(previous_pose, "previous_pose")
    model, model_w = _model_arrays(model_positions, model_weights)

    if any(not (isinstance(s, int) and s >= 1) for s in strides):
        raise ValueError(f"strides must be integers >= 1, got {strides}")
    # only pixels on the strides' common grid are ever read: the rest is prepared there alone
    base = math.gcd(*strides)
    grid_depth = depth[::base, ::base]
    valid = np.isfinite(grid_depth) & (grid_depth > MIN_DEPTH_M)
    if callable(sigma_m):
        grid_sigma = np.asarray(sigma_m(np.where(valid, grid_depth, 0.0).astype(np.float32)), dtype=np.float32)
        if grid_sigma.shape != grid_depth.shape:
            raise ValueError(f"sigma_m gave {grid_sigma.shape} sigmas for {grid_depth.shape} depths")
    else:
        grid_sigma = np.asarray(sigma_m, dtype=np.float32)[::base, ::base]
    median_depth = float(np.median(grid_depth[valid])) if valid.any() else 1.0
    fx = float(matrix[0, 0])
    cell_stride = max(1, math.ceil(voxel * fx / median_depth))
    safe_sigma = np.where(valid, np.maximum(np.nan_to_num(grid_sigma, nan=SIGMA_FLOOR_M), 0.0), 1.0)
    safe_sigma = np.sqrt(safe_sigma**2 + SIGMA_FLOOR_M**2).astype(np.float32)
    clean = np.where(valid, grid_depth, 0.0).astype(np.float32)

    relative = np.eye(4)  # T_reference_camera: the reference camera is the prediction's
    # the model is rendered once, at the finest reference stride; coarser levels take every r-th pixel of it
    finest = max(min(strides), cell_stride)
    shape = (-(-depth.shape[0] // finest), -(-depth.shape[1] // finest))
    rendered = _render(model, model_w, pose=predicted, K=_scaled(matrix, finest), shape=shape,
                       band_m=RENDER_BAND_VOXELS * voxel, fill_holes=True)  # fmt: skip
    renders: dict[int, tuple[FloatArray, FloatArray, FloatArray]] = {}
    information = np.zeros((6, 6))
    inliers = pixels = 0
    sum_r2 = sum_z2 = 0.0
    for level, (stride, steps, distance) in enumerate(zip(strides, iterations, max_distance_m, strict=True)):
        source_k = _scaled(matrix, stride)
        step = stride // base
        source = _tracking.vertex_map(np.ascontiguousarray(clean[::step, ::step]), *_focal(source_k))
        source_normals = _tracking.normal_map(source, 1, 0.05 * median_depth * stride)
        source_sigma = np.ascontiguousarray(safe_sigma[::step, ::step])
        subsample = max(1, max(stride, cell_stride) // finest)
        ref_stride = finest * subsample
        if ref_stride not in renders:
            ref = np.ascontiguousarray(rendered[::subsample, ::subsample])
            normals = _tracking.normal_map(ref, 1, 0.05 * median_depth * ref_stride)
            renders[ref_stride] = (ref, normals, _scaled(matrix, ref_stride))
        reference, reference_normals, ref_k = renders[ref_stride]
        last = level == len(strides) - 1
        for step in range(steps + (1 if last else 0)):
            sums = _tracking.normal_equations(
                source,
                source_normals,
                source_sigma,
                reference,
                reference_normals,
                np.ascontiguousarray(relative[:3, :3]),
                np.ascontiguousarray(relative[:3, 3]),
                *_focal(ref_k),
                float(distance),
                MIN_NORMAL_COSINE,
                HUBER_SIGMAS,
            )
            information, gradient, inliers, sum_r2, sum_z2 = _tracking.unpack_sums(sums)
            if last and step == steps:
                break  # the final pass only measures the pose found
            if inliers < MIN_LEVEL_INLIERS:
                break  # too few pairs at this level to trust a step: the next, finer level goes on from here
            update = _solve(information, -gradient)
            # a step longer than the pairs' distance bound (or 10 degrees) only follows noise: shortened
            longest = max(np.linalg.norm(update[3:]) / distance, np.linalg.norm(update[:3]) / MAX_STEP_RAD, 1.0)
            update = update / longest
            relative = _exp(update) @ relative
            if np.linalg.norm(update[:3]) < 1e-5 and np.linalg.norm(update[3:]) < 1e-5:
                if last:
                    continue  # go on to the final measuring pass
                break
        if last:
            pixels = int(np.count_nonzero(source[:, :, 2] > 0))

    pose = orthonormalised(predicted @ relative)
    dof = max(inliers - 6, 1)
    chi2_per_dof = sum_z2 / dof
    inflation = PIXEL_CORRELATION * max(1.0, chi2_per_dof)
    rel_covariance = np.linalg.pinv(information) * inflation if inliers >= 6 else np.full((6, 6), np.inf)
    adjoint = _adjoint(predicted)
    covariance = adjoint @ rel_covariance @ adjoint.T if inliers >= 6 else rel_covariance

    scale = np.diag([1.0 / median_depth] * 3 + [1.0] * 3)
    eigen = np.linalg.eigvalsh(scale @ information @ scale) if inliers >= 6 else np.zeros(6)
    condition = float(eigen[0] / eigen[-1]) if eigen[-1] > 0 else 0.0
    motion = rigid_inverse(previous) @ pose
    speed_m = float(np.linalg.norm(pose[:3, 3] - previous[:3, 3])) / dt
    speed_deg = _angle_deg(motion[:3, :3]) / dt
    deviation_m = float(np.linalg.norm(pose[:3, 3] - predicted[:3, 3]))
    deviation_deg = _angle_deg(predicted[:3, :3].T @ pose[:3, :3])
    ratio = inliers / pixels if pixels else 0.0
    normalised = math.sqrt(sum_z2 / inliers) if inliers else math.inf
    rmse = math.sqrt(sum_r2 / inliers) if inliers else math.inf

    failures = _failures(
        bounds,
        ratio=ratio,
        normalised=normalised,
        condition=condition,
        speed_m=speed_m,
        speed_deg=speed_deg,
        deviation_m=deviation_m,
        deviation_deg=deviation_deg,
    )
    if not np.isfinite(pose).all():
        failures.append("a non-finite pose")
        pose = predicted.copy()
    coverage = math.nan
    if bounds.min_model_coverage > 0:
        stride = max(strides[-1], cell_stride)
        coverage = _model_coverage(
            np.where(np.isfinite(depth), depth, 0.0), model, model_w, pose=pose, K=matrix, stride=stride,
            band_m=RENDER_BAND_VOXELS * voxel,
            distance_m=max_distance_m[-1],
        )  # fmt: skip
        if not coverage >= bounds.min_model_coverage:
            failures.append(f"the frame explains {coverage:.2f} of the model's view < {bounds.min_model_coverage:.2f}")
    pose.setflags(write=False)
    covariance.setflags(write=False)
    return TrackingResult(
        pose=pose,
        covariance=covariance,
        inlier_ratio=ratio,
        rmse_m=rmse,
        normalised_rmse=normalised,
        condition=condition,
        speed_m_s=speed_m,
        speed_deg_s=speed_deg,
        prior_deviation_m=deviation_m,
        prior_deviation_deg=deviation_deg,
        inliers=inliers,
        pixels=pixels,
        model_coverage=coverage,
        accepted=not failures,
        reason="; ".join(failures),
        seconds=time.perf_counter() - start,
    )


def _failures(
    bounds: TrackingBounds,
    *,
    ratio: float,
    normalised: float,
    condition: float,
    speed_m: float,
    speed_deg: float,
    deviation_m: float,
    deviation_deg: float,
) -> list[str]:
    """Each bound of ``bounds`` the measures fail, with the values (``not x >= bound``: NaN fails)."""
    failures = []
    if not ratio >= bounds.min_inlier_ratio:
        failures.append(f"inlier ratio {ratio:.2f} < {bounds.min_inlier_ratio:.2f}")
    if not normalised <= bounds.max_normalised_rmse:
        failures.append(f"residuals {normalised:.2f} sigma rms > {bounds.max_normalised_rmse:.2f}")
    if not condition >= bounds.min_condition:
        failures.append(f"degenerate geometry: condition {condition:.1e} < {bounds.min_condition:.1e}")
    if not speed_m <= bounds.max_speed_m_s:
        failures.append(f"speed {speed_m:.2f} m/s > {bounds.max_speed_m_s:.2f}")
    if not speed_deg <= bounds.max_speed_deg_s:
        failures.append(f"rotation {speed_deg:.0f} deg/s > {bounds.max_speed_deg_s:.0f}")
    if not (deviation_m <= bounds.max_prior_deviation_m and deviation_deg <= bounds.max_prior_deviation_deg):
        failures.append(f"{deviation_m:.3f} m and {deviation_deg:.1f} deg from the motion prior")
    return failures


def _model_coverage(
    depth: NDArray[np.float32],
    model: FloatArray,
    weights: FloatArray,
    *,
    pose: FloatArray,
    K: FloatArray,
    stride: int,
    band_m: float,
    distance_m: float,
) -> float:
    """The share of the model's pixels (rendered from ``pose`` every ``stride`` pixels, holes left) where the
    depth (H, W; 0 = none) is within ``distance_m`` of the model or nearer (an occluder)."""
    shape = (-(-depth.shape[0] // stride), -(-depth.shape[1] // stride))
    rendered = _render(model, weights, pose=pose, K=_scaled(K, stride), shape=shape, band_m=band_m,
                       fill_holes=False)[:, :, 2]  # fmt: skip
    measured = depth[::stride, ::stride][: shape[0], : shape[1]]
    seen = rendered > 0
    if not seen.any():
        return 0.0
    explained = (measured > 0) & (measured < rendered + distance_m)
    return float(np.count_nonzero(explained & seen) / np.count_nonzero(seen))


def _scaled(matrix: FloatArray, stride: int) -> FloatArray:
    """Intrinsics of the image that keeps every stride-th row and column (pixel i of it is pixel stride i)."""
    scaled = matrix.copy()
    scaled[:2] /= stride
    return scaled


def _focal(matrix: FloatArray) -> tuple[float, float, float, float]:
    return float(matrix[0, 0]), float(matrix[1, 1]), float(matrix[0, 2]), float(matrix[1, 2])


def _fill_holes(vertices: FloatArray) -> FloatArray:
    """Empty pixels take the nearest (smallest z) of their 8 neighbours."""
    height, width, _ = vertices.shape
    padded = np.zeros((height + 2, width + 2, 3))
    padded[1:-1, 1:-1] = vertices
    z = np.where(padded[:, :, 2] > 0, padded[:, :, 2], np.inf)
    best = np.full((height, width), np.inf)
    filled = vertices.copy()
    empty = vertices[:, :, 2] <= 0
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            window = z[1 + di : 1 + di + height, 1 + dj : 1 + dj + width]
            take = empty & (window < best)
            best[take] = window[take]
            filled[take] = padded[1 + di : 1 + di + height, 1 + dj : 1 + dj + width][take]
    return filled


def _solve(information: FloatArray, rhs: FloatArray) -> FloatArray:
    """H^-1 rhs, with the directions H barely constrains left alone (a degenerate frame does not blow up)."""
    values, vectors = np.linalg.eigh(information)
    keep = values > values[-1] * 1e-9
    return np.asarray(vectors[:, keep] @ ((vectors[:, keep].T @ rhs) / values[keep]))


def _exp(twist: FloatArray) -> FloatArray:
    """(4, 4) exp of a twist (omega, t) with rotation by Rodrigues' formula (translation applied as is: the
    steps are small)."""
    omega, t = twist[:3], twist[3:]
    angle = float(np.linalg.norm(omega))
    skew = np.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]])
    if angle < 1e-12:
        rotation = np.eye(3) + skew
    else:
        rotation = np.eye(3) + math.sin(angle) / angle * skew + (1 - math.cos(angle)) / angle**2 * (skew @ skew)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, t
    return out


def _adjoint(transform: FloatArray) -> FloatArray:
    """(6, 6) adjoint of T for (omega, t) twists: T exp(xi) = exp(Ad xi) T."""
    rotation, translation = transform[:3, :3], transform[:3, 3]
    skew = np.array(
        [
            [0.0, -translation[2], translation[1]],
            [translation[2], 0.0, -translation[0]],
            [-translation[1], translation[0], 0.0],
        ]
    )
    out = np.zeros((6, 6))
    out[:3, :3] = rotation
    out[3:, 3:] = rotation
    out[3:, :3] = skew @ rotation
    return out


def _angle_deg(rotation: FloatArray) -> float:
    cosine = (float(np.trace(rotation)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, cosine))))
