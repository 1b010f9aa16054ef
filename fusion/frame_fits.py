"""Local fits of one depth frame on its own image grid: lambda_i of Sec. 3.2 for every pixel, compiled.

A depth frame is a grid: the neighbours of a pixel's point are the points of the pixels around it, so the
local fit of Eq. 3 needs no search. For each valid pixel i, C_i = sum_j phi_i(|p_ij|) p_ij p_ij^T over the
valid pixels j of the (2r + 1)^2 window around it (p_ij = p_j - p_i, Eq. 3), with Eq. 11's kernel
phi_i(d) = exp(-d^2 / sigma_i^2) cut at 3 sigma_i (as the batch core cuts it), and
lambda_i = lambda_min / (lambda_0 + lambda_1 + lambda_2) (Sec. 3.2); the confidence is 1 - 3 lambda_i.

sigma_i is per pixel (Eq. 11's own sigma_i). ``ingest.frame_to_points`` sets it to a multiple of the pixel's
footprint z_i * stride / f, the grid's sample spacing at that depth, as the batch core scales sigma_i with
the local spacing eta_i: the window then holds the same kernel mass at every depth and lambda_i measures the
scatter relative to the sampling, invariant under similarity transforms as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange
from numpy.typing import ArrayLike, NDArray

from fusion._validation import as_positive_int

# OpenMP first, as in fusion._cells: numba tries TBB first and warns when the installed TBB is too old.
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]  # type: ignore[attr-defined]

FloatArray = NDArray[np.float64]
F32 = NDArray[np.float32]
I32 = NDArray[np.int32]
NO_FIT = 1.0 / 3.0  # lambda of a pixel with too few neighbours: all directions alike, confidence 0
_NEWTON_STEPS = 6
# float32 constants, so that the compiled window sums stay in float32 (a float literal would promote them)
_F32_0, _F32_1, _F32_9 = np.float32(0.0), np.float32(1.0), np.float32(9.0)
_F32_1_2, _F32_1_6, _F32_1_24 = np.float32(1 / 2), np.float32(1 / 6), np.float32(1 / 24)
_F32_1_32, _F32_1_120, _F32_1_720 = np.float32(1 / 32), np.float32(1 / 120), np.float32(1 / 720)


@dataclass(frozen=True, eq=False)
class GridFits:
    """Per-pixel local fits of one frame, arrays (H, W).

    variation: lambda_i of Sec. 3.2 in [0, 1/3]; NaN where the pixel has no point; ``NO_FIT`` (1/3) where it
    has fewer than ``min_neighbours`` neighbours within 3 sigma_i (or they are all at its own position).
    neighbours: valid window pixels within 3 sigma_i of the pixel's point, the pixel itself not counted.
    """

    variation: FloatArray
    neighbours: NDArray[np.int32]

    @property
    def confidence(self) -> FloatArray:
        """1 - 3 lambda_i in [0, 1] (NaN where the pixel has no point)."""
        return np.asarray(1.0 - 3.0 * self.variation)


def grid_fits(
    points: ArrayLike,
    *,
    sigma_m: float | ArrayLike,
    radius_px: int = 2,
    min_neighbours: int = 4,
) -> GridFits:
    """lambda_i (Eq. 3, Eq. 11, Sec. 3.2) of every pixel of a back-projected frame, from its image window.

    points: (H, W, 3) the frame's points (any one frame: camera or world), non-finite where a pixel has none.
    sigma_m: Eq. 11's sigma_i in metres, a scalar or (H, W) per pixel. radius_px: r of the (2r+1)^2 window.
    min_neighbours: fewer neighbours than this (within 3 sigma_i) gives ``NO_FIT``.
    """
    grid = np.asarray(points, dtype=np.float64)
    if grid.ndim != 3 or grid.shape[2] != 3:
        raise ValueError(f"points must be (H, W, 3), got {grid.shape}")
    planes = [np.ascontiguousarray(grid[:, :, axis], dtype=np.float32) for axis in range(3)]
    return grid_fits_planes(*planes, sigma_m=sigma_m, radius_px=radius_px, min_neighbours=min_neighbours)


def grid_fits_planes(
    x: F32,
    y: F32,
    z: F32,
    *,
    sigma_m: float | ArrayLike,
    radius_px: int = 2,
    min_neighbours: int = 4,
) -> GridFits:
    """:func:`grid_fits` of points given as three (H, W) float32 coordinate planes (NaN where no point).

    The window sums run in float32, four lanes at a time: the differences p_j - p_i of float32 coordinates
    are exact, and the sums' rounding (~1e-7 of the trace) is far below any lambda that matters.
    """
    planes = [np.ascontiguousarray(plane, dtype=np.float32) for plane in (x, y, z)]
    if planes[0].ndim != 2 or not planes[0].shape == planes[1].shape == planes[2].shape:
        raise ValueError(f"x, y, z must be (H, W) planes of one shape, got {[p.shape for p in planes]}")
    radius = as_positive_int(radius_px, name="radius_px")
    least = as_positive_int(min_neighbours, name="min_neighbours")
    sigma = np.asarray(sigma_m, dtype=np.float32)
    if sigma.ndim == 0:
        sigma = np.full(planes[0].shape, sigma, dtype=np.float32)
    elif sigma.shape != planes[0].shape:
        raise ValueError(f"sigma_m must be a scalar or {planes[0].shape}, got {sigma.shape}")
    inv_sigma2 = np.empty(planes[0].shape, dtype=np.float32)
    if _inverse_variances(planes[0], planes[1], planes[2], np.ascontiguousarray(sigma), inv_sigma2) > 0:
        raise ValueError("sigma_m must be finite and > 0 at every pixel with a point")
    variation = np.empty(planes[0].shape)
    neighbours = np.empty(planes[0].shape, dtype=np.int32)
    _grid_variation(planes[0], planes[1], planes[2], inv_sigma2, radius, least, variation, neighbours)
    return GridFits(variation=variation, neighbours=neighbours)


@njit(cache=True, nogil=True)
def _inverse_variances(xs: F32, ys: F32, zs: F32, sigma: F32, inv_sigma2: F32) -> int:
    """inv_sigma2 = 1 / sigma^2 at pixels with a point, NaN elsewhere; how many points have no valid sigma."""
    bad = 0
    for row in range(xs.shape[0]):
        for col in range(xs.shape[1]):
            s = sigma[row, col]
            if not (np.isfinite(xs[row, col]) and np.isfinite(ys[row, col]) and np.isfinite(zs[row, col])):
                inv_sigma2[row, col] = np.nan
            elif np.isfinite(s) and s > 0:
                inv_sigma2[row, col] = _F32_1 / (s * s)
            else:
                inv_sigma2[row, col] = np.nan
                bad += 1
    return bad


@njit(cache=True, nogil=True, parallel=True)
def _grid_variation(
    xs: F32, ys: F32, zs: F32, inv_sigma2: F32, radius: int, min_neighbours: int, variation: FloatArray, neighbours: I32
) -> None:
    """Fill variation (H, W) and neighbours (H, W) one image row at a time, bands of rows in parallel.

    For each window offset a row's pixels are summed in one contiguous loop (:func:`_add_offset`), which the
    compiler vectorises; a pixel-by-pixel loop over each window cost 3x more.
    """
    height, width = xs.shape
    bands = min(height, 16)
    for band in prange(bands):
        sums = np.empty((7, width), dtype=np.float32)  # xx xy xz yy yz zz, neighbour count
        settled = np.empty(width, dtype=np.bool_)
        for row in range(band * height // bands, (band + 1) * height // bands):
            sums[:] = 0.0
            for r in range(max(row - radius, 0), min(row + radius + 1, height)):
                for dc in range(-radius, radius + 1):
                    lo, hi = max(0, -dc), min(width, width - dc)
                    _add_offset(
                        xs[row, lo:hi], ys[row, lo:hi], zs[row, lo:hi], inv_sigma2[row, lo:hi],
                        xs[r, lo + dc : hi + dc], ys[r, lo + dc : hi + dc], zs[r, lo + dc : hi + dc],
                        sums[:, lo:hi],
                    )  # fmt: skip
            _newton_variation(sums, variation[row], settled)
            for col in range(width):
                count = int(sums[6, col])
                neighbours[row, col] = count
                if not np.isfinite(inv_sigma2[row, col]):
                    variation[row, col] = np.nan
                    neighbours[row, col] = 0
                elif count < min_neighbours or not sums[0, col] + sums[3, col] + sums[5, col] > 0.0:
                    variation[row, col] = NO_FIT
                elif not settled[col]:
                    xx, xy, xz = np.float64(sums[0, col]), np.float64(sums[1, col]), np.float64(sums[2, col])
                    yy, yz, zz = np.float64(sums[3, col]), np.float64(sums[4, col]), np.float64(sums[5, col])
                    exact = _smallest_eigenvalue(xx, xy, xz, yy, yz, zz) / (xx + yy + zz)
                    variation[row, col] = min(max(exact, 0.0), NO_FIT)


@njit(cache=True, nogil=True)
def _newton_variation(sums: F32, variation: FloatArray, settled: NDArray[np.bool_]) -> None:
    """lambda_min / trace of one row's window sums (7, W), and whether Newton settled it.

    Newton's method on the characteristic cubic from 0, branch-free so that it vectorises: the cubic is
    increasing and concave on [0, lambda_min], so the iterates rise monotonically to lambda_min, within a few
    steps where lambda_min is well below the other two eigenvalues (a surface). Where the last step is still
    above 1e-9 of the trace (a nearly repeated lambda_min) the caller takes the closed form instead.
    """
    for col in range(sums.shape[1]):
        xx, xy, xz = np.float64(sums[0, col]), np.float64(sums[1, col]), np.float64(sums[2, col])
        yy, yz, zz = np.float64(sums[3, col]), np.float64(sums[4, col]), np.float64(sums[5, col])
        trace = xx + yy + zz
        minors = xx * yy - xy * xy + xx * zz - xz * xz + yy * zz - yz * yz
        det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz)
        lam = 0.0
        step = 0.0
        for _ in range(_NEWTON_STEPS):
            value = ((lam - trace) * lam + minors) * lam - det
            slope = (3.0 * lam - 2.0 * trace) * lam + minors
            step = -value / slope if slope > 0.0 else 0.0
            lam += step
        variation[col] = min(max(lam / trace, 0.0), NO_FIT) if trace > 0.0 else NO_FIT
        settled[col] = abs(step) <= 1e-9 * trace


@njit(cache=True, nogil=True, fastmath={"contract"})
def _add_offset(cx: F32, cy: F32, cz: F32, inv_sigma2: F32, nx: F32, ny: F32, nz: F32, sums: F32) -> None:
    """sums[:, i] += phi_i p_ij p_ij^T (and 1 to the count) for one window offset along a row of pixels i.

    Neighbours beyond 3 sigma_i, without a point (NaN) or at p_i itself add nothing. Branch-free, so that it
    vectorises. Only FMA contraction of fastmath (full fastmath, 3% faster, would let the compiler assume
    no NaNs, which the comparisons rely on to screen pixels without a point).
    """
    for i in range(cx.shape[0]):
        dx = nx[i] - cx[i]
        dy = ny[i] - cy[i]
        dz = nz[i] - cz[i]
        t = (dx * dx + dy * dy + dz * dz) * inv_sigma2[i]
        inside = (t <= _F32_9) & (t > _F32_0)
        w = _exp_neg(t) if inside else _F32_0
        dx = dx if inside else _F32_0
        dy = dy if inside else _F32_0
        dz = dz if inside else _F32_0
        wx, wy = w * dx, w * dy
        sums[0, i] += wx * dx
        sums[1, i] += wx * dy
        sums[2, i] += wx * dz
        sums[3, i] += wy * dy
        sums[4, i] += wy * dz
        sums[5, i] += w * dz * dz
        sums[6, i] += _F32_1 if inside else _F32_0


@njit(cache=True, nogil=True, inline="always")
def _exp_neg(t: np.float32) -> np.float32:
    """exp(-t) for 0 <= t <= 9 in float32 without a libm call, so that the loop vectorises: exp(-t/32) by its
    degree-6 Taylor polynomial (t/32 <= 0.29: error <= 3e-8), squared five times (error <= 1e-6)."""
    u = t * _F32_1_32
    e = _F32_1 - u * (_F32_1 - u * (_F32_1_2 - u * (_F32_1_6 - u * (_F32_1_24 - u * (_F32_1_120 - u * _F32_1_720)))))
    e = e * e
    e = e * e
    e = e * e
    e = e * e
    return e * e


@njit(cache=True, nogil=True, inline="always")
def _smallest_eigenvalue(xx: float, xy: float, xz: float, yy: float, yz: float, zz: float) -> float:
    """Smallest eigenvalue of a symmetric PSD 3x3 matrix (trigonometric closed form, Smith 1961)."""
    mean = (xx + yy + zz) / 3.0
    off = xy * xy + xz * xz + yz * yz
    spread = (xx - mean) ** 2 + (yy - mean) ** 2 + (zz - mean) ** 2 + 2.0 * off
    if spread <= 1e-300:
        return mean
    p = np.sqrt(spread / 6.0)
    ax, ay, az = (xx - mean) / p, (yy - mean) / p, (zz - mean) / p
    bxy, bxz, byz = xy / p, xz / p, yz / p
    half_det = 0.5 * (ax * (ay * az - byz * byz) - bxy * (bxy * az - byz * bxz) + bxz * (bxy * byz - ay * bxz))
    angle = np.arccos(min(1.0, max(-1.0, half_det))) / 3.0
    return float(mean + 2.0 * p * np.cos(angle + 2.0 * np.pi / 3.0))
