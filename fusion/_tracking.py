"""Compiled kernels of projective frame-to-model tracking (``fusion.tracking``): vertex and normal maps, the
model's splat rendering, and the point-to-plane normal equations of one Gauss-Newton step."""

from __future__ import annotations

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# columns of the per-row sums of one step: H (21 upper-triangle entries), g (6), then inliers, sum r^2,
# sum (r / sigma)^2
_H_ENTRIES = 21
SUM_COLUMNS = _H_ENTRIES + 6 + 3


@njit(cache=True, nogil=True, parallel=True)
def vertex_map(depth: NDArray[np.float32], fx: float, fy: float, cx: float, cy: float) -> FloatArray:
    """(H, W, 3) camera-frame points of a depth image (z = 0 where the depth is not finite and > 0)."""
    height, width = depth.shape
    out = np.zeros((height, width, 3))
    for i in prange(height):
        for j in range(width):
            z = depth[i, j]
            if z > 0.0 and np.isfinite(z):
                out[i, j, 0] = (j - cx) / fx * z
                out[i, j, 1] = (i - cy) / fy * z
                out[i, j, 2] = z
    return out


@njit(cache=True, nogil=True, parallel=True)
def normal_map(vertices: FloatArray, step: int, max_jump_m: float) -> FloatArray:
    """(H, W, 3) unit normals of a vertex map by central differences ``step`` pixels apart, facing the camera;
    zero where a neighbour is missing or farther than ``max_jump_m`` (a depth discontinuity)."""
    height, width, _ = vertices.shape
    out = np.zeros((height, width, 3))
    for i in prange(step, height - step):
        for j in range(step, width - step):
            if vertices[i, j, 2] <= 0.0:
                continue
            if vertices[i, j + step, 2] <= 0.0 or vertices[i, j - step, 2] <= 0.0:
                continue
            if vertices[i + step, j, 2] <= 0.0 or vertices[i - step, j, 2] <= 0.0:
                continue
            ax = vertices[i, j + step, 0] - vertices[i, j - step, 0]
            ay = vertices[i, j + step, 1] - vertices[i, j - step, 1]
            az = vertices[i, j + step, 2] - vertices[i, j - step, 2]
            bx = vertices[i + step, j, 0] - vertices[i - step, j, 0]
            by = vertices[i + step, j, 1] - vertices[i - step, j, 1]
            bz = vertices[i + step, j, 2] - vertices[i - step, j, 2]
            jump2 = max_jump_m * max_jump_m
            if ax * ax + ay * ay + az * az > jump2 or bx * bx + by * by + bz * bz > jump2:
                continue
            nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
            norm = np.sqrt(nx * nx + ny * ny + nz * nz)
            if norm == 0.0:
                continue
            if nx * vertices[i, j, 0] + ny * vertices[i, j, 1] + nz * vertices[i, j, 2] > 0.0:
                norm = -norm
            out[i, j, 0], out[i, j, 1], out[i, j, 2] = nx / norm, ny / norm, nz / norm
    return out


@njit(cache=True, nogil=True)
def render_points(
    points: FloatArray,
    weights: FloatArray,
    rotation: FloatArray,
    translation: FloatArray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    height: int,
    width: int,
    min_depth_m: float,
    band_m: float,
) -> FloatArray:
    """(H, W, 3) rendering of world points (M, 3) with weights (M,) by a camera x_cam = rotation @ x + translation:
    each pixel holds the weighted mean camera-frame position of the points projected onto it within ``band_m``
    behind the nearest of them (z = 0: none). Keeping only the nearest would pull the surface towards the
    camera: a noisy surface spans several cells along a ray, and the nearest holds its nearer half."""
    count = points.shape[0]
    nearest = np.full((height, width), np.inf)
    pixel = np.full(count, -1, np.int64)
    camera = np.empty((count, 3))
    for k in range(count):
        x, y, z = points[k, 0], points[k, 1], points[k, 2]
        cz = rotation[2, 0] * x + rotation[2, 1] * y + rotation[2, 2] * z + translation[2]
        if cz <= min_depth_m:
            continue
        cx_ = rotation[0, 0] * x + rotation[0, 1] * y + rotation[0, 2] * z + translation[0]
        cy_ = rotation[1, 0] * x + rotation[1, 1] * y + rotation[1, 2] * z + translation[1]
        u = int(np.floor(fx * cx_ / cz + cx + 0.5))
        v = int(np.floor(fy * cy_ / cz + cy + 0.5))
        if u < 0 or v < 0 or u >= width or v >= height:
            continue
        pixel[k] = v * width + u
        camera[k, 0], camera[k, 1], camera[k, 2] = cx_, cy_, cz
        if cz < nearest[v, u]:
            nearest[v, u] = cz
    sums = np.zeros((height, width, 4))
    for k in range(count):
        index = pixel[k]
        if index < 0:
            continue
        v, u = index // width, index % width
        if camera[k, 2] > nearest[v, u] + band_m:
            continue
        w = weights[k]
        sums[v, u, 0] += w * camera[k, 0]
        sums[v, u, 1] += w * camera[k, 1]
        sums[v, u, 2] += w * camera[k, 2]
        sums[v, u, 3] += w
    out = np.zeros((height, width, 3))
    for v in range(height):
        for u in range(width):
            if sums[v, u, 3] > 0.0:
                out[v, u] = sums[v, u, :3] / sums[v, u, 3]
    return out


@njit(cache=True, nogil=True, parallel=True)
def normal_equations(
    source_vertices: FloatArray,
    source_normals: FloatArray,
    source_sigma: NDArray[np.float32],
    reference_vertices: FloatArray,
    reference_normals: FloatArray,
    rotation: FloatArray,
    translation: FloatArray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    max_distance_m: float,
    min_normal_cosine: float,
    huber_k: float,
) -> FloatArray:
    """Per-row sums (H_source, SUM_COLUMNS) of the weighted point-to-plane normal equations of one step.

    Each source pixel p = rotation @ v + translation (in the reference camera) is projected with (fx, fy, cx,
    cy) onto the reference maps; the pair is an inlier when both have a normal, |p - q| <= max_distance_m and
    n_q . (rotation @ n_v) >= min_normal_cosine. Residual r = n_q . (p - q), Jacobian of a left perturbation
    (omega, t): [p x n_q, n_q], weight Huber(r / sigma) / sigma^2.
    """
    height, width, _ = source_vertices.shape
    ref_height, ref_width, _ = reference_vertices.shape
    sums = np.zeros((height, SUM_COLUMNS))
    r00, r01, r02 = rotation[0, 0], rotation[0, 1], rotation[0, 2]
    r10, r11, r12 = rotation[1, 0], rotation[1, 1], rotation[1, 2]
    r20, r21, r22 = rotation[2, 0], rotation[2, 1], rotation[2, 2]
    t0, t1, t2 = translation[0], translation[1], translation[2]
    max_d2 = max_distance_m * max_distance_m
    for i in prange(height):
        row = sums[i]
        jac = np.empty(6)
        for j in range(width):
            vx, vy, vz = source_vertices[i, j, 0], source_vertices[i, j, 1], source_vertices[i, j, 2]
            mx, my, mz = source_normals[i, j, 0], source_normals[i, j, 1], source_normals[i, j, 2]
            if vz <= 0.0 or (mx == 0.0 and my == 0.0 and mz == 0.0):
                continue
            px = r00 * vx + r01 * vy + r02 * vz + t0
            py = r10 * vx + r11 * vy + r12 * vz + t1
            pz = r20 * vx + r21 * vy + r22 * vz + t2
            if pz <= 0.0:
                continue
            u = int(np.floor(fx * px / pz + cx + 0.5))
            v = int(np.floor(fy * py / pz + cy + 0.5))
            if u < 0 or v < 0 or u >= ref_width or v >= ref_height:
                continue
            qz = reference_vertices[v, u, 2]
            nx, ny, nz = reference_normals[v, u, 0], reference_normals[v, u, 1], reference_normals[v, u, 2]
            if qz <= 0.0 or (nx == 0.0 and ny == 0.0 and nz == 0.0):
                continue
            dx = px - reference_vertices[v, u, 0]
            dy = py - reference_vertices[v, u, 1]
            dz = pz - qz
            if dx * dx + dy * dy + dz * dz > max_d2:
                continue
            rotated_x = r00 * mx + r01 * my + r02 * mz
            rotated_y = r10 * mx + r11 * my + r12 * mz
            rotated_z = r20 * mx + r21 * my + r22 * mz
            if nx * rotated_x + ny * rotated_y + nz * rotated_z < min_normal_cosine:
                continue
            r = nx * dx + ny * dy + nz * dz
            sigma = source_sigma[i, j]
            scaled = abs(r) / sigma
            weight = (1.0 if scaled <= huber_k else huber_k / scaled) / (sigma * sigma)
            jac[0] = py * nz - pz * ny
            jac[1] = pz * nx - px * nz
            jac[2] = px * ny - py * nx
            jac[3], jac[4], jac[5] = nx, ny, nz
            k = 0
            for a in range(6):
                wa = weight * jac[a]
                for b in range(a, 6):
                    row[k] += wa * jac[b]
                    k += 1
                row[_H_ENTRIES + a] += wa * r
            row[_H_ENTRIES + 6] += 1.0
            row[_H_ENTRIES + 7] += r * r
            row[_H_ENTRIES + 8] += scaled * scaled
    return sums


@njit(cache=True, nogil=True, parallel=True)
def point_covariances_of_pose(points: FloatArray, sigma: FloatArray) -> FloatArray:
    """(N, 3, 3) J Sigma J^T with J = [-[p]_x, I] for each point p (N, 3) and a pose covariance Sigma (6, 6)."""
    out = np.empty((points.shape[0], 3, 3))
    for n in prange(points.shape[0]):
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        jac = np.zeros((3, 6))
        jac[0, 1], jac[0, 2] = z, -y
        jac[1, 0], jac[1, 2] = -z, x
        jac[2, 0], jac[2, 1] = y, -x
        jac[0, 3] = jac[1, 4] = jac[2, 5] = 1.0
        for i in range(3):
            for j in range(i, 3):
                total = 0.0
                for a in range(6):
                    if jac[i, a] == 0.0:
                        continue
                    for b in range(6):
                        total += jac[i, a] * sigma[a, b] * jac[j, b]
                out[n, i, j] = total
                out[n, j, i] = total
    return out


def unpack_sums(sums: FloatArray) -> tuple[FloatArray, FloatArray, int, float, float]:
    """(H (6, 6), g (6,), inliers, sum r^2, sum (r / sigma)^2) of ``normal_equations``' per-row sums."""
    total = sums.sum(axis=0)
    information = np.zeros((6, 6))
    information[np.triu_indices(6)] = total[:_H_ENTRIES]
    information = information + np.triu(information, 1).T
    return (
        information,
        total[_H_ENTRIES : _H_ENTRIES + 6],
        int(total[_H_ENTRIES + 6]),
        float(total[_H_ENTRIES + 7]),
        float(total[_H_ENTRIES + 8]),
    )
