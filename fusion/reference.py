"""Literal O(N^2) evaluation of the paper's equations, for testing the fast path on small inputs.

No truncation, no KD-tree: every sum runs over all samples, exactly as printed (with the exact sphere
normalisation of Eq. 4 used throughout scanfuse, see :func:`fusion.likelihood_map`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion._validation import as_covariances, as_points

FloatArray = NDArray[np.float64]


def reference_spacing(points: ArrayLike, *, k: int) -> FloatArray:
    """eta_i from the distance to the k-th nearest other sample, by brute force (N, )."""
    pts = as_points(points, min_count=k + 1)
    dist = np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))
    radius = np.sort(dist, axis=1)[:, k]
    m = pts.shape[1] - 1
    ball = math.pi ** (m / 2) / math.gamma(m / 2 + 1)
    return np.asarray((ball / k) ** (1.0 / m) * radius)


def reference_covariances(
    points: ArrayLike, *, scale: float, k: int, covariances: ArrayLike | None = None
) -> tuple[FloatArray, FloatArray]:
    """C_i of Eq. 3 (or C-bar^xi_i of Eq. 8, the j = i term left out) and sigma_i, summed over all j."""
    pts = as_points(points, min_count=k + 1)
    n, d = pts.shape
    sigma = scale * reference_spacing(pts, k=k)
    diff = pts[:, None, :] - pts[None, :, :]  # p_ij, (N, N, d)
    d2 = (diff**2).sum(-1)
    if covariances is None:
        w = np.exp(-d2 / sigma[:, None] ** 2)
        return np.einsum("ij,ija,ijb->iab", w, diff, diff), sigma
    omega = as_covariances(covariances, count=n, dim=d)
    tr = np.trace(omega, axis1=1, axis2=2)
    w = np.exp(-(d2 + tr[:, None] + tr[None, :]) / sigma[:, None] ** 2)  # phi^xi_ij, Eq. 7
    np.fill_diagonal(w, 0.0)
    cov = np.einsum("ij,ija,ijb->iab", w, diff, diff)
    cov += omega * w.sum(1)[:, None, None] + np.einsum("ij,jab->iab", w, omega)
    return cov, sigma


def reference_variation(cov: FloatArray) -> FloatArray:
    """lambda_min / trace of each matrix (Section 3.2), by ``numpy.linalg.eigvalsh``."""
    eig = np.linalg.eigvalsh(cov)
    return np.asarray(eig[:, 0] / eig.sum(axis=1))


def reference_maps(
    points: ArrayLike, cov: FloatArray, sigma: FloatArray, x: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """F_P(x) (Eqs. 2, 4, 5) and C_P(x) (Eq. 6), summed over all samples, for queries x (M, d)."""
    pts = as_points(points)
    q = as_points(x, name="x")
    d = pts.shape[1]
    sphere = 2.0 * math.pi ** (d / 2) / math.gamma(d / 2)
    c_norm = (sphere / d) * np.trace(cov, axis1=1, axis2=2)
    offset = q[:, None, :] - pts[None, :, :]  # (M, N, d)
    r2 = (offset**2).sum(-1)
    quad = np.einsum("mna,nab,mnb->mn", offset, cov, offset)
    f_i = np.where(r2 > 0, quad / np.where(r2 > 0, r2, 1.0), np.trace(cov, axis1=1, axis2=2) / d) / c_norm
    phi = np.exp(-r2 / sigma[None, :] ** 2)
    variation = reference_variation(cov)
    return (f_i * phi).sum(1), (variation[None, :] * phi).sum(1)


def reference_covariance_at(
    x: ArrayLike,
    points: ArrayLike,
    *,
    sigma: float,
    weights: ArrayLike | None = None,
    covariances: ArrayLike | None = None,
    x_covariance: ArrayLike | None = None,
) -> FloatArray:
    """C(x) of Eq. 3 at one place x (d,) over all samples (N, d), each weighted by ``weights`` (Sec. 6.2;
    default 1), with the kernel of Eq. 11 at a fixed ``sigma``; with ``covariances`` (N, d, d) and the noise of
    x, ``x_covariance`` (d, d), C-bar of Eq. 8 with the weights phi^xi of Eq. 7. No truncation. (d, d)."""
    pts = as_points(points)
    n, d = pts.shape
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64).reshape(n)
    diff = pts - np.asarray(x, dtype=np.float64).reshape(1, d)
    d2 = (diff**2).sum(1)
    if covariances is None:
        phi = w * np.exp(-d2 / sigma**2)
        return np.asarray(np.einsum("n,na,nb->ab", phi, diff, diff))
    omega = as_covariances(covariances, count=n, dim=d)
    own = np.zeros((d, d)) if x_covariance is None else np.asarray(x_covariance, dtype=np.float64).reshape(d, d)
    tr = np.trace(omega, axis1=1, axis2=2)
    phi = w * np.exp(-(d2 + np.trace(own) + tr) / sigma**2)
    return np.asarray(np.einsum("n,na,nb->ab", phi, diff, diff) + own * phi.sum() + np.einsum("n,nab->ab", phi, omega))
