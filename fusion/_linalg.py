"""Batched eigen-analysis of small symmetric positive semi-definite matrices.

``numpy.linalg.eigh`` on a stack of 3x3 matrices costs about 1 us per matrix; the closed forms below
(Smith 1961 for 3x3, compiled, and the quadratic formula for 2x2) are several times faster and accurate to a few ulps
of the largest eigenvalue, which is all the variation ``lambda_min / trace`` needs. Other dimensions,
and the rare matrices whose smallest eigenvalue is not simple, go through ``eigh``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# Relative gap below which two eigenvalues count as equal: the eigenvector of the smallest one is then
# not unique (coincident points, or a line in 3D) and the neighbourhood is flagged degenerate. The
# trigonometric 3x3 formula resolves a repeated eigenvalue only to about sqrt(eps) * trace, hence 1e-6.
_DEGENERACY_TOLERANCE = 1e-6


def smallest_eigenpairs(cov: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """Smallest eigenvalue, its unit eigenvector, the trace and a degeneracy flag of each matrix.

    Parameters
    ----------
    cov : (N, d, d) ndarray
        Symmetric positive semi-definite matrices.

    Returns
    -------
    lambda_min : (N,) ndarray, clipped at 0.
    eigvec : (N, d) ndarray, unit vectors (sign normalised so that the largest component is positive).
    trace : (N,) ndarray.
    degenerate : (N,) bool ndarray, True where the smallest eigenvalue is repeated (within
        ``1e-6 * trace``), so that no unique eigenvector exists, or where the trace is zero.
    """
    n, d, _ = cov.shape
    trace = np.trace(cov, axis1=1, axis2=2).copy()
    if n == 0:
        return np.zeros(0), np.zeros((0, d)), trace, np.zeros(0, dtype=bool)
    if d == 3:
        lam_min, lam_mid, vec = _smallest_3x3(cov)
    elif d == 2:
        lam_min, lam_mid, vec = _smallest_2x2(cov)
    else:
        w, v = np.linalg.eigh(cov)
        lam_min, lam_mid, vec = w[:, 0], w[:, 1], v[:, :, 0]
    scale = np.maximum(trace, np.finfo(np.float64).tiny)
    degenerate = (lam_mid - lam_min <= _DEGENERACY_TOLERANCE * scale) | (trace <= 0.0)
    bad = degenerate | ~np.isfinite(vec).all(axis=1)
    if bad.any():
        # eigh gives a deterministic (if arbitrary) vector where the closed form has none.
        w, v = np.linalg.eigh(cov[bad])
        lam_min[bad] = w[:, 0]
        vec[bad] = v[:, :, 0]
    lam_min = np.clip(lam_min, 0.0, None)
    vec = _canonical_sign(vec)
    return lam_min, vec, trace, degenerate


def _smallest_2x2(cov: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    half_sum = 0.5 * (a + c)
    radius = np.hypot(0.5 * (a - c), b)
    lam_min = half_sum - radius
    lam_max = half_sum + radius
    # Two candidate eigenvectors from the two rows of (C - lambda_min I); take the better conditioned.
    v1 = np.stack([b, lam_min - a], axis=1)
    v2 = np.stack([lam_min - c, b], axis=1)
    n1 = np.einsum("ij,ij->i", v1, v1)
    n2 = np.einsum("ij,ij->i", v2, v2)
    vec = np.where((n1 >= n2)[:, None], v1, v2)
    norm = np.sqrt(np.maximum(n1, n2))
    with np.errstate(invalid="ignore", divide="ignore"):
        vec = vec / norm[:, None]
    return lam_min, lam_max, vec


def _smallest_3x3(cov: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    n = cov.shape[0]
    lam_min, lam_mid, vec = np.empty(n), np.empty(n), np.empty((n, 3))
    _smallest_3x3_rows(np.ascontiguousarray(cov), lam_min, lam_mid, vec)
    return lam_min, lam_mid, vec


@njit(cache=True, nogil=True, parallel=True)
def _smallest_3x3_rows(cov: FloatArray, lam_min: FloatArray, lam_mid: FloatArray, vec: FloatArray) -> None:
    """Smith's trigonometric eigenvalues of each 3x3 matrix and the unit eigenvector of the smallest."""
    for i in prange(cov.shape[0]):
        a, d, f = cov[i, 0, 0], cov[i, 1, 1], cov[i, 2, 2]
        b, c, e = cov[i, 0, 1], cov[i, 0, 2], cov[i, 1, 2]
        q = (a + d + f) / 3.0
        off = b * b + c * c + e * e
        p2 = (a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2.0 * off
        p = math.sqrt(p2 / 6.0)
        inv_p = 1.0 / p if p > 0 else 0.0
        ba, bd, bf = (a - q) * inv_p, (d - q) * inv_p, (f - q) * inv_p
        bb, bc, be = b * inv_p, c * inv_p, e * inv_p
        half_det = 0.5 * (ba * (bd * bf - be * be) - bb * (bb * bf - be * bc) + bc * (bb * be - bd * bc))
        phi = math.acos(min(max(half_det, -1.0), 1.0)) / 3.0
        lam_max = q + 2.0 * p * math.cos(phi)
        low = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
        lam_min[i] = low
        lam_mid[i] = 3.0 * q - lam_max - low
        # The eigenvector of lambda_min is orthogonal to the rows of (C - lambda_min I): the cross product
        # of two of its rows, choosing the pair with the largest cross product for conditioning.
        a0, d0, f0 = a - low, d - low, f - low
        x, y, z = b * e - c * d0, c * b - a0 * e, a0 * d0 - b * b
        norm = x * x + y * y + z * z
        x02, y02, z02 = b * f0 - c * e, c * c - a0 * f0, a0 * e - b * c
        n02 = x02 * x02 + y02 * y02 + z02 * z02
        if n02 > norm:
            x, y, z, norm = x02, y02, z02, n02
        x12, y12, z12 = d0 * f0 - e * e, e * c - b * f0, b * e - d0 * c
        n12 = x12 * x12 + y12 * y12 + z12 * z12
        if n12 > norm:
            x, y, z, norm = x12, y12, z12, n12
        inv_norm = 1.0 / math.sqrt(norm) if norm > 0 else math.nan
        vec[i, 0], vec[i, 1], vec[i, 2] = x * inv_norm, y * inv_norm, z * inv_norm


def _canonical_sign(vec: FloatArray) -> FloatArray:
    """Flip each vector so that its component of largest magnitude is positive (a stable sign)."""
    idx = np.argmax(np.abs(vec), axis=1)
    sign = np.sign(vec[np.arange(len(vec)), idx])
    sign[sign == 0] = 1.0
    return np.asarray(vec * sign[:, None])
