"""Fused per-pixel loops compiled with numba: one pass instead of ~30 numpy temporaries per frame.

Pure functions over arrays; their references: the numpy back-projection in tests/ingest/test_backprojection.py,
the depth codes themselves in tests/ingest/test_datasets.py.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@njit(cache=True, nogil=True)
def backproject_rays(
    z: FloatArray,
    x_over_z: FloatArray,
    y_over_z: FloatArray,
    range_over_z: FloatArray,
    sigma_lateral: FloatArray,
    sigma_depth: FloatArray,
    rotation: FloatArray,
    translation: FloatArray,
    points: FloatArray,
    covariances: FloatArray,
) -> None:
    """Fill points (N, 3) = R p_cam + t and covariances (N, 3, 3) = sl^2 I + (sa^2 - sl^2) r r^T.

    p_cam = z (x/z, y/z, 1); r = R p_cam / |p_cam| is the unit viewing ray in the output frame and
    sa = sigma_depth * range / z the sigma along it.
    """
    for i in range(z.shape[0]):
        zi = z[i]
        cx = x_over_z[i] * zi
        cy = y_over_z[i] * zi
        inv_range = 1.0 / (range_over_z[i] * zi)
        r0 = (rotation[0, 0] * cx + rotation[0, 1] * cy + rotation[0, 2] * zi) * inv_range
        r1 = (rotation[1, 0] * cx + rotation[1, 1] * cy + rotation[1, 2] * zi) * inv_range
        r2 = (rotation[2, 0] * cx + rotation[2, 1] * cy + rotation[2, 2] * zi) * inv_range
        distance = 1.0 / inv_range
        points[i, 0] = r0 * distance + translation[0]
        points[i, 1] = r1 * distance + translation[1]
        points[i, 2] = r2 * distance + translation[2]
        lateral_var = sigma_lateral[i] * sigma_lateral[i]
        along = sigma_depth[i] * range_over_z[i]
        excess = along * along - lateral_var
        covariances[i, 0, 0] = excess * r0 * r0 + lateral_var
        covariances[i, 1, 1] = excess * r1 * r1 + lateral_var
        covariances[i, 2, 2] = excess * r2 * r2 + lateral_var
        c01 = excess * r0 * r1
        c02 = excess * r0 * r2
        c12 = excess * r1 * r2
        covariances[i, 0, 1] = c01
        covariances[i, 1, 0] = c01
        covariances[i, 0, 2] = c02
        covariances[i, 2, 0] = c02
        covariances[i, 1, 2] = c12
        covariances[i, 2, 1] = c12


@njit(cache=True, nogil=True)
def incidence_angles(
    depth: NDArray[np.float32], x_over_z: FloatArray, y_over_z: FloatArray, pixels: NDArray[np.int64]
) -> FloatArray:
    """Angle (rad) between each pixel's viewing ray and the surface normal from central differences.

    depth (H, W); x_over_z, y_over_z flat (H*W,); pixels flat indices (N,). A pixel whose four neighbours
    are not all valid (finite, > 0) gets 0, the frontal value of the noise models.
    """
    height, width = depth.shape
    out = np.zeros(pixels.shape[0])
    for i in range(pixels.shape[0]):
        p = pixels[i]
        row = p // width
        col = p - row * width
        if row == 0 or col == 0 or row == height - 1 or col == width - 1:
            continue
        zl = depth[row, col - 1]
        zr = depth[row, col + 1]
        zu = depth[row - 1, col]
        zd = depth[row + 1, col]
        if not (
            zl > 0 and zr > 0 and zu > 0 and zd > 0 and zl < np.inf and zr < np.inf and zu < np.inf and zd < np.inf
        ):
            continue
        du0 = x_over_z[p + 1] * zr - x_over_z[p - 1] * zl
        du1 = y_over_z[p + 1] * zr - y_over_z[p - 1] * zl
        du2 = zr - zl
        dv0 = x_over_z[p + width] * zd - x_over_z[p - width] * zu
        dv1 = y_over_z[p + width] * zd - y_over_z[p - width] * zu
        dv2 = zd - zu
        n0 = du1 * dv2 - du2 * dv1
        n1 = du2 * dv0 - du0 * dv2
        n2 = du0 * dv1 - du1 * dv0
        norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        x = x_over_z[p]
        y = y_over_z[p]
        ray_norm = np.sqrt(x * x + y * y + 1.0)
        if norm == 0.0:
            continue
        cosine = abs(n0 * x + n1 * y + n2) / (norm * ray_norm)
        out[i] = np.arccos(min(cosine, 1.0))
    return out


@njit(cache=True, nogil=True)
def depth_codes(depth: NDArray[np.float32], metres_per_unit: float, saturated: int) -> NDArray[np.uint16]:
    """(H, W) float32 metres -> (H, W) depth codes round(depth / metres_per_unit) (halves to even), in one pass:
    NaN, 0 and negative depths -> 0; +inf, -inf and codes beyond ``saturated`` -> ``saturated``."""
    height, width = depth.shape
    out = np.empty((height, width), np.uint16)
    top = np.float64(saturated)
    for i in range(height):
        for j in range(width):
            d = np.float64(depth[i, j])
            if np.isnan(d):
                out[i, j] = 0
                continue
            code = np.rint(d / metres_per_unit)
            if not np.isfinite(code) or code >= top:
                out[i, j] = saturated
            elif code > 0.0:
                out[i, j] = np.uint16(code)
            else:
                out[i, j] = 0
    return out
