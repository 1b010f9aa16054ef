"""Local weighted least-squares fits of a point cloud: Pauly, Mitra & Guibas 2004, Sections 3-5.

For every sample p_i this computes the adaptive kernel width sigma_i (Eq. 11), the weighted covariance
C_i (Eq. 3) or, with per-point noise covariances Omega_i, its expectation C-bar^xi_i (Eqs. 7-8), and from
its eigenvalues the surface variation lambda_i = lambda_min / trace (Section 3.2) and the normal.

Neighbourhoods are truncated at ``cutoff * sigma_i`` (3 by default: the Gaussian weight there is
e^-9 ~ 1.2e-4 and the truncated share of the second moment about 0.1%), by radius, never by count. One
compiled pass (``fusion._neighbours``) walks uniform grids of the points and accumulates each C_i without
materialising neighbour pairs, so time is O(N log N) and memory O(N); ``fusion.reference`` holds the
literal O(N^2) equations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from fusion._linalg import smallest_eigenpairs
from fusion._neighbours import Grid, kth_neighbour_distance, weighted_covariances
from fusion._validation import as_covariances, as_points, as_positive_float, as_positive_int

FloatArray = NDArray[np.float64]

DEFAULT_CUTOFF = 3.0  # neighbourhoods end at cutoff * h, where exp(-(d/h)^2) = e^-9 ~ 1.2e-4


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

    The spacing eta_i is computed once and shared by all scales. Evaluate the maps of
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
    grids: dict[float, Grid] = {}  # built once, shared by the spacing and every scale
    spacing = _spacing_from_kth(kth_neighbour_distance(pts, k=k, grids=grids), dim=pts.shape[1], k=k)
    return [_fit(pts, spacing, scale=s, k=k, noise=noise, cutoff=cutoff, grids=grids) for s in scale_values]


def estimate_spacing(points: FloatArray, *, k: int, tree: cKDTree | None = None) -> FloatArray:
    """Local sample spacing eta_i from the k nearest neighbours (the sampling density of [PKKG03]).

    With r_i the distance to the k-th nearest other sample, the k neighbours cover the (d-1)-ball of
    radius r_i on the surface, so each sample owns an area |B^{d-1}| r_i^{d-1} / k, and eta_i is the side of
    that area: eta_i = (|B^{d-1}| r_i^{d-1} / k)^(1 / (d-1)). In 3D eta_i = r_i sqrt(pi / k); for curves in
    2D eta_i = 2 r_i / k, the mean gap between samples. Returns (N,) spacings; 0 where k others coincide.
    """
    if tree is None:
        radius = kth_neighbour_distance(points, k=k)
    else:  # spacing of other points (``points``) among the tree's samples
        dist, _ = tree.query(points, k=k + 1, workers=-1)
        radius = dist[:, k]
    return _spacing_from_kth(radius, dim=points.shape[1], k=k)


def _spacing_from_kth(radius: FloatArray, *, dim: int, k: int) -> FloatArray:
    """eta_i = (|B^{d-1}| r_i^{d-1} / k)^(1 / (d-1)) from the k-th neighbour distances r_i (N,)."""
    m = dim - 1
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
    spacing: FloatArray,
    *,
    scale: float,
    k: int,
    noise: FloatArray | None,
    cutoff: float,
    grids: dict[float, Grid],
) -> LocalFits:
    d = pts.shape[1]
    sigma = scale * spacing
    cov = weighted_covariances(pts, sigma, cutoff * sigma, noise, grids=grids)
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
    """Write C_i (or C-bar^xi_i) of ``rows`` into ``out`` (truncated at ``radius``, never by count).

    Kept for :mod:`fusion.resampling`; ``tree``, ``noise_trace`` and ``first_k`` are no longer needed.
    """
    query = np.zeros(len(pts), dtype=bool)
    query[rows] = True
    weighted_covariances(pts, sigma, radius, noise, query=query, out=out)
