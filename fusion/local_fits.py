"""Local weighted least-squares fits of a point cloud: Pauly, Mitra & Guibas 2004, Sections 3-5.

For every sample p_i this computes the adaptive kernel width sigma_i (Eq. 11), the weighted covariance
C_i (Eq. 3) or, with per-point noise covariances Omega_i, its expectation C-bar^xi_i (Eqs. 7-8), and from
its eigenvalues the surface variation lambda_i = lambda_min / trace (Section 3.2) and the normal.

Neighbourhoods are truncated at ``cutoff * sigma_i`` (3 by default: the Gaussian weight there is
e^-9 ~ 1.2e-4 and the truncated share of the second moment about 0.1%) and found with a KD-tree in chunks,
so time is O(N log N) and memory O(chunk); ``fusion.reference`` holds the literal O(N^2) equations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from fusion._linalg import smallest_eigenpairs
from fusion._validation import as_covariances, as_points, as_positive_float, as_positive_int

FloatArray = NDArray[np.float64]

DEFAULT_CUTOFF = 3.0  # neighbourhoods end at cutoff * h, where exp(-(d/h)^2) = e^-9 ~ 1.2e-4
# Rows per neighbourhood chunk: bounds the (chunk, K, d) work arrays to a few tens of MB.
_CHUNK_ROWS = 16384


class PointRows:
    """``count`` N and ``dim`` d of an object holding (N, d) ``points``: the fits of one point set."""

    points: FloatArray

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    @property
    def dim(self) -> int:
        return int(self.points.shape[1])


@dataclass(frozen=True, eq=False)
class LocalFits(PointRows):
    """Per-point local fits of a point set in R^d (arrays of N rows).

    Attributes
    ----------
    points : (N, d) sample positions p_i.
    spacing : (N,) local sample spacing eta_i (see :func:`estimate_spacing`).
    sigma : (N,) kernel width sigma_i = scale * eta_i (Eq. 11).
    C : (N, d, d) weighted covariance C_i (Eq. 3), or C-bar^xi_i (Eq. 8) when noise covariances are given.
    variation : (N,) lambda_i = lambda_min / trace(C_i), in [0, 1/d] (Section 3.2); 0 is a perfect fit.
    normals : (N, d) unit eigenvector of lambda_min (sign: largest component positive).
    confidence : (N,) 1 - d * lambda_i in [0, 1]; 1 means a perfect linear fit.
    degenerate : (N,) bool, True where the normal is not unique (coincident points, a line in 3D, no
        neighbour inside the kernel). Such points get a defined, arbitrary normal; where trace(C_i) = 0 the
        variation is set to 1/d (no preferred direction) and the point adds nothing to the likelihood map.
    covariances : (N, d, d) noise covariances Omega_i, or None for noise-free analysis.
    scale, k, cutoff : the parameters the fits were computed with.
    """

    points: FloatArray
    spacing: FloatArray
    sigma: FloatArray
    C: FloatArray
    variation: FloatArray
    normals: FloatArray
    confidence: FloatArray
    degenerate: NDArray[np.bool_]
    covariances: FloatArray | None
    scale: float
    k: int
    cutoff: float

    @property
    def nbytes(self) -> int:
        """Bytes held by the arrays of these fits."""
        arrays: list[NDArray[np.generic]] = [self.points, self.spacing, self.sigma, self.C, self.variation]
        arrays += [self.normals, self.confidence, self.degenerate]
        if self.covariances is not None:
            arrays.append(self.covariances)
        return int(sum(a.nbytes for a in arrays))


def analyze(
    points: ArrayLike,
    *,
    scale: float = 1.0,
    k: int = 8,
    covariances: ArrayLike | None = None,
    cutoff: float = DEFAULT_CUTOFF,
) -> LocalFits:
    """Local fits of every point (Eqs. 3, 7, 8, 11 and Section 3.2).

    Parameters
    ----------
    points : (N, d) array_like, d >= 2, N >= k + 1, finite.
    scale : global scale sigma of Eq. 11 (sigma_i = scale * eta_i), > 0.
    k : neighbours used to estimate the spacing eta_i, >= 1.
    covariances : optional (N, d, d) symmetric PSD noise covariances Omega_i. When given, weights are the
        phi^xi_ij of Eq. 7 and the matrix is C-bar^xi_i of Eq. 8 (the j = i term, whose noise difference
        xi_i - xi_i is zero, is left out of the sums).
    cutoff : neighbourhoods are truncated at ``cutoff * sigma_i``.

    Returns
    -------
    LocalFits

    Raises
    ------
    ValueError
        On NaN/inf, wrong shapes, d < 2, fewer than k + 1 points, non-positive scale, k or cutoff, or
        covariances that are not symmetric positive semi-definite.
    """
    return scale_space(points, [scale], k=k, covariances=covariances, cutoff=cutoff)[0]


def scale_space(
    points: ArrayLike,
    scales: Sequence[float],
    *,
    k: int = 8,
    covariances: ArrayLike | None = None,
    cutoff: float = DEFAULT_CUTOFF,
) -> list[LocalFits]:
    """The scale-space of Section 5: local fits of the same points for several global scales sigma.

    The spacing eta_i and the KD-tree are computed once and shared by all scales. Evaluate the maps of
    each returned :class:`LocalFits` with :func:`fusion.likelihood_map` / :func:`fusion.confidence_map`.

    Parameters
    ----------
    points : (N, d) array_like.
    scales : sequence of S positive global scales.
    k, covariances, cutoff : as in :func:`analyze`.

    Returns
    -------
    list of S LocalFits, in the order of ``scales``.
    """
    k = as_positive_int(k, name="k")
    pts = as_points(points, min_count=k + 1)
    scale_values = [as_positive_float(s, name="scale") for s in scales]
    if not scale_values:
        raise ValueError("scales must contain at least one scale")
    cutoff = as_positive_float(cutoff, name="cutoff")
    noise = None if covariances is None else as_covariances(covariances, count=len(pts), dim=pts.shape[1])
    tree = cKDTree(pts)
    spacing = estimate_spacing(pts, k=k, tree=tree)
    return [_fit(pts, tree, spacing, scale=s, k=k, noise=noise, cutoff=cutoff) for s in scale_values]


def estimate_spacing(points: FloatArray, *, k: int, tree: cKDTree | None = None) -> FloatArray:
    """Local sample spacing eta_i from the k nearest neighbours (the sampling density of [PKKG03]).

    With r_i the distance to the k-th nearest other sample, the k neighbours cover the (d-1)-ball of
    radius r_i on the surface, so each sample owns an area |B^{d-1}| r_i^{d-1} / k, and eta_i is the side of
    that area: eta_i = (|B^{d-1}| r_i^{d-1} / k)^(1 / (d-1)). In 3D eta_i = r_i sqrt(pi / k); for curves in
    2D eta_i = 2 r_i / k, the mean gap between samples. Returns (N,) spacings; 0 where k others coincide.
    """
    tree = cKDTree(points) if tree is None else tree
    dist, _ = tree.query(points, k=k + 1, workers=-1)
    radius = dist[:, k]
    m = points.shape[1] - 1
    ball = math.pi ** (m / 2) / math.gamma(m / 2 + 1)
    spacing: FloatArray = (ball / k) ** (1.0 / m) * radius
    return spacing


def _expected_support(dim: int, scale: float, cutoff: float) -> int:
    """Neighbours expected inside ``cutoff * sigma`` on a (d-1)-manifold sampled at spacing eta."""
    m = dim - 1
    ball = float(math.pi ** (m / 2) / math.gamma(m / 2 + 1))
    return math.ceil(ball * (cutoff * scale) ** m) + 1


def _fit(
    pts: FloatArray,
    tree: cKDTree,
    spacing: FloatArray,
    *,
    scale: float,
    k: int,
    noise: FloatArray | None,
    cutoff: float,
) -> LocalFits:
    n, d = pts.shape
    sigma = scale * spacing
    radius = cutoff * sigma
    cov = np.zeros((n, d, d))
    noise_trace = None if noise is None else np.trace(noise, axis1=1, axis2=2)
    # Twice the neighbours expected on a surface: few rows need the second, larger query.
    first_k = min(n, max(k + 1, 2 * _expected_support(d, scale, cutoff)))
    # Chunks of similar radius let each KD-tree query prune at a tight distance bound.
    by_radius = np.argsort(radius, kind="stable")
    for start in range(0, n, _CHUNK_ROWS):
        rows = by_radius[start : start + _CHUNK_ROWS]
        _accumulate_chunk(pts, tree, rows, sigma, radius, noise, noise_trace, first_k, out=cov)
    lam_min, normals, trace, degenerate = smallest_eigenpairs(cov)
    with np.errstate(invalid="ignore", divide="ignore"):
        variation = np.where(trace > 0, lam_min / trace, 1.0 / d)
    variation = np.clip(variation, 0.0, 1.0 / d)
    return LocalFits(
        points=pts,
        spacing=spacing,
        sigma=sigma,
        C=cov,
        variation=variation,
        normals=normals,
        confidence=1.0 - d * variation,
        degenerate=degenerate,
        covariances=noise,
        scale=scale,
        k=k,
        cutoff=cutoff,
    )


def _accumulate_chunk(
    pts: FloatArray,
    tree: cKDTree,
    rows: NDArray[np.intp],
    sigma: FloatArray,
    radius: FloatArray,
    noise: FloatArray | None,
    noise_trace: FloatArray | None,
    first_k: int,
    *,
    out: FloatArray,
) -> None:
    """Write C_i (or C-bar^xi_i) of ``rows`` into ``out``; re-query with twice the neighbours wherever
    the k-nearest list did not reach the cutoff radius, so truncation is by radius, never by count."""
    n = len(pts)
    columns = np.ascontiguousarray(pts.T)
    kq = first_k
    pending = rows
    while len(pending):
        bound = float(radius[pending].max()) * (1 + 1e-12)
        dist, idx = tree.query(pts[pending], k=kq, distance_upper_bound=bound, workers=-1)
        if kq == 1:
            dist, idx = dist[:, None], idx[:, None]
        if kq < n:
            short = dist[:, -1] <= radius[pending]
        else:
            short = np.zeros(len(pending), dtype=bool)
        done = ~short
        if done.any():
            out[pending[done]] = _weighted_covariance(
                pts, columns, pending[done], dist[done], idx[done], sigma, radius, noise, noise_trace
            )
        pending = pending[short]
        kq = min(n, 2 * kq)


def _weighted_covariance(
    pts: FloatArray,
    columns: FloatArray,
    rows: NDArray[np.intp],
    dist: FloatArray,
    idx: NDArray[np.intp],
    sigma: FloatArray,
    radius: FloatArray,
    noise: FloatArray | None,
    noise_trace: FloatArray | None,
) -> FloatArray:
    """sum_j w_ij p_ij p_ij^T over the given neighbour lists (Eq. 3), plus the noise terms of Eq. 8.

    The (rows, K) neighbour lists are flattened to the pairs inside the cutoff, so the work is the number
    of pairs however unevenly they are spread over the rows; every row has at least itself.
    """
    n_rows, d = len(rows), pts.shape[1]
    pts_t = columns
    owner, col = np.nonzero(dist <= radius[rows, None])  # row-major: pairs grouped by row
    starts = np.searchsorted(owner, np.arange(n_rows))
    centre = rows[owner]
    other = idx[owner, col]
    d2 = dist[owner, col] ** 2
    sig2 = sigma[centre] ** 2
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if noise is None or noise_trace is None:
            w = np.where(sig2 > 0, np.exp(-d2 / sig2), 0.0)
        else:
            eff = d2 + noise_trace[centre] + noise_trace[other]
            w = np.where((sig2 > 0) & (other != centre), np.exp(-eff / sig2), 0.0)
    # Coordinate by coordinate: gathering from (N,) columns is about twice as fast as from (N, d) rows.
    diff = [pts_t[a][centre] - pts_t[a][other] for a in range(d)]
    weighted = [w * diff_a for diff_a in diff]
    upper = [(a, b) for a in range(d) for b in range(a, d)]
    terms = np.empty((len(w), len(upper)))
    for t, (a, b) in enumerate(upper):
        np.multiply(weighted[a], diff[b], out=terms[:, t])
    sums = np.add.reduceat(terms, starts, axis=0)
    cov = np.empty((n_rows, d, d))
    for t, (a, b) in enumerate(upper):
        cov[:, a, b] = sums[:, t]
        cov[:, b, a] = sums[:, t]
    if noise is not None:
        wsum = np.add.reduceat(w, starts)
        cov += noise[rows] * wsum[:, None, None]
        neighbour_noise = noise[other].reshape(len(w), d * d) * w[:, None]
        cov += np.add.reduceat(neighbour_noise, starts, axis=0).reshape(n_rows, d, d)
    return cov
