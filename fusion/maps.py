"""The likelihood map F_P (Eqs. 2, 4, 5) and the confidence map C_P (Eq. 6), with and without noise.

Both maps are sums over samples i of a term weighted by phi_i(|x - p_i|) = exp(-|x - p_i|^2 / sigma_i^2)
(Eq. 11). Terms are truncated at ``fits.cutoff * sigma_i`` (plus three noise standard deviations when the
fits carry noise covariances); the pairs (sample, query) inside that radius are found with KD-trees over
samples grouped by kernel width, so the work is proportional to the number of contributing pairs.

Convention: C_P is the paper's "confidence map", a weighted sum of surface variations lambda_i, so LARGER
values mean LESS confidence (0 on a perfect linear fit). Per point, ``LocalFits.confidence`` = 1 - d*lambda_i
is the intuitive score in [0, 1].
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
from numpy.polynomial.hermite_e import hermegauss
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from fusion._validation import as_points
from fusion.local_fits import LocalFits

FloatArray = NDArray[np.float64]

# Gauss-Hermite nodes per axis for the noise convolution of Eq. 10 (5^2 = 25 nodes per pair in 2D,
# 3^3 = 27 in 3D). Measured against Monte Carlo: within 4% of the map's peak in 2D with noise of a third
# of sigma_i; the error grows with the noise, as F_i is not smooth where x - xi = p_i.
NOISE_NODES_PER_AXIS = {2: 5}
_DEFAULT_NOISE_NODES = 3
# Queries per evaluation chunk: bounds the pair arrays (and memory) per step, and is the step of ``progress`` (a
# job is cancelled, or a server stops, at a progress report).
QUERY_CHUNK = 32768
# Samples are grouped by kernel width in bands of this ratio, each searched with its own radius.
_BAND_RATIO = 1.5


def likelihood_map(fits: LocalFits, x: ArrayLike, *, progress: Callable[[float], None] | None = None) -> FloatArray:
    """Likelihood F_P(x) that a surface through the samples passes through each query point.

    F_P(x) = sum_i F_i(x) phi_i(|x - p_i|), F_i(x) = q^T C_i q / c_i with q = (x - p_i)/|x - p_i| (Eqs. 2, 5).
    The normalisation is the exact integral of q^T C_i q over the unit sphere of directions,
    c_i = (|S^{d-1}| / d) tr(C_i) (pi tr C_i in 2D, 4 pi / 3 tr C_i in 3D); the paper's Eq. 4 prints
    (pi / 2) tr(C_i), which differs only by a constant factor per dimension. At x = p_i, where q is
    undefined, q^T C_i q is replaced by its mean over directions, tr(C_i) / d.

    With noise covariances in ``fits`` this is the expected map of Eqs. 9-10, F^xi_P(x) =
    sum_i E_xi[F^xi_i(x - xi) phi_i(|x - xi - p_i|)] with xi ~ N(0, Omega_i) and C-bar^xi_i in F^xi_i. The
    convolution with the anisotropic Gaussian g_i is evaluated by tensor Gauss-Hermite quadrature along
    the principal axes of Omega_i (5 nodes per axis in 2D, 3 in 3D), which the tests check against Monte
    Carlo; it assumes, as the paper does, noise small against the kernel width sigma_i.

    Parameters
    ----------
    fits : LocalFits from :func:`fusion.analyze`.
    x : (M, d) query points.
    progress : called with the fraction of the points done after each ``QUERY_CHUNK`` of them.

    Returns
    -------
    (M,) non-negative likelihood values.
    """
    return evaluate_maps(fits, x, likelihood=True, confidence=False, progress=progress)[0]


def confidence_map(fits: LocalFits, x: ArrayLike) -> FloatArray:
    """The paper's confidence map C_P(x) = sum_i lambda_i phi_i(|x - p_i|) (Eq. 6).

    Larger values mean LESS confidence: lambda_i is 0 for a perfect linear fit and 1/d when no direction
    is preferred. With noise covariances in ``fits`` this is the expected map E[C_P(x)], in closed form:
    E[phi_i(|x - p_i - xi|)] = det(I + 2 Omega_i / sigma_i^2)^(-1/2) exp(-r^T (sigma_i^2 I / 2 + Omega_i)^-1 r / 2)
    with r = x - p_i, and lambda_i from C-bar^xi_i (Eq. 8).

    Parameters and result as in :func:`likelihood_map`: ``fits`` from :func:`fusion.analyze`, ``x`` (M, d)
    query points; (M,) non-negative values.
    """
    return evaluate_maps(fits, x, likelihood=False, confidence=True)[1]


def evaluate_maps(
    fits: LocalFits,
    x: ArrayLike,
    *,
    likelihood: bool = True,
    confidence: bool = True,
    progress: Callable[[float], None] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Both maps at the query points in one pass over the contributing pairs.

    Returns ``(F_P(x), C_P(x))``, each (M,); a map not asked for comes back as zeros. ``progress`` is called with
    the fraction of the points done after each ``QUERY_CHUNK`` of them.
    """
    queries = as_points(x, name="x", min_count=0)
    if queries.shape[1] != fits.dim:
        raise ValueError(f"x has dimension {queries.shape[1]} but the fits are {fits.dim}-dimensional")
    m = len(queries)
    f_out = np.zeros(m)
    c_out = np.zeros(m)
    if m == 0:
        return f_out, c_out
    # Only samples whose kernel can reach the queries' bounding box take part (a cheap upper bound on the
    # noise reach: sqrt(tr Omega) >= the largest noise standard deviation).
    reach = fits.cutoff * fits.sigma
    if fits.covariances is not None:
        reach = reach + 3.0 * np.sqrt(np.trace(fits.covariances, axis1=1, axis2=2))
    lower, upper = queries.min(axis=0), queries.max(axis=0)
    near = (fits.sigma > 0) & np.all(
        (fits.points >= lower - reach[:, None]) & (fits.points <= upper + reach[:, None]), axis=1
    )
    terms = _SampleTerms(fits, np.flatnonzero(near))
    for start in range(0, m, QUERY_CHUNK):
        chunk = slice(start, min(start + QUERY_CHUNK, m))
        q = queries[chunk]
        for sample, query, offset in _pairs(terms, q):
            if likelihood:
                f_out[chunk] += np.bincount(query, weights=terms.likelihood(sample, offset), minlength=len(q))
            if confidence:
                c_out[chunk] += np.bincount(query, weights=terms.confidence(sample, offset), minlength=len(q))
        if progress is not None:
            progress(chunk.stop / m)
    return f_out, c_out


class _SampleTerms:
    """Per-sample constants of the map terms for the samples ``rows``, indexed 0..len(rows)-1."""

    def __init__(self, fits: LocalFits, rows: NDArray[np.intp]) -> None:
        d = fits.dim
        self.points = fits.points[rows]
        self.dim = d
        sphere = 2.0 * math.pi ** (d / 2) / math.gamma(d / 2)  # |S^{d-1}|
        cov = fits.C[rows]
        trace = np.trace(cov, axis1=1, axis2=2)
        norm = (sphere / d) * trace
        # Samples with tr(C_i) = 0 (no neighbour in the kernel) get F_i = 0.
        inv_norm = np.where(norm > 0, 1.0 / np.where(norm > 0, norm, 1.0), 0.0)
        self.c_normalised = cov * inv_norm[:, None, None]
        self.mean_quad = trace / d * inv_norm
        sigma = fits.sigma[rows]
        self.sigma2 = sigma**2
        self.variation = fits.variation[rows]
        self.active = sigma > 0
        self.noise = None if fits.covariances is None else fits.covariances[rows]
        if self.noise is None:
            self.radius = fits.cutoff * sigma
            return
        omega, axes = np.linalg.eigh(self.noise)
        omega = np.clip(omega, 0.0, None)
        self.radius = fits.cutoff * sigma + 3.0 * np.sqrt(omega[:, -1])
        # Gauss-Hermite offsets xi = V diag(sqrt(omega)) z for the tensor grid z, and their weights.
        nodes, weights = hermegauss(NOISE_NODES_PER_AXIS.get(d, _DEFAULT_NOISE_NODES))
        weights = weights / weights.sum()
        grid = np.stack(np.meshgrid(*([nodes] * d), indexing="ij"), axis=-1).reshape(-1, d)
        self.node_weights = np.prod(np.stack(np.meshgrid(*([weights] * d), indexing="ij"), -1).reshape(-1, d), 1)
        self.node_offsets = np.einsum("nab,gb->nga", axes * np.sqrt(omega)[:, None, :], grid)
        # Closed form of E[phi_i] for the confidence map.
        kernel_cov = self.sigma2[:, None, None] * np.eye(d) / 2.0 + self.noise
        with np.errstate(invalid="ignore", divide="ignore"):
            self.kernel_precision = np.linalg.inv(np.where(self.active[:, None, None], kernel_cov, np.eye(d)))
            ratio = np.linalg.det(np.eye(d) + 2.0 * self.noise / np.where(self.active, self.sigma2, 1.0)[:, None, None])
        self.kernel_scale = np.where(self.active, 1.0 / np.sqrt(ratio), 0.0)

    def _noise_free_likelihood(self, sample: NDArray[np.intp], offset: FloatArray) -> FloatArray:
        r2 = np.einsum("pa,pa->p", offset, offset)
        quad = np.einsum("pa,pab,pb->p", offset, self.c_normalised[sample], offset)
        with np.errstate(invalid="ignore", divide="ignore"):
            f = np.where(r2 > 0, quad / np.where(r2 > 0, r2, 1.0), self.mean_quad[sample])
            phi = np.exp(-r2 / self.sigma2[sample])
        return np.asarray(f * phi)

    def likelihood(self, sample: NDArray[np.intp], offset: FloatArray) -> FloatArray:
        """F_i(x) phi_i(|x - p_i|) per pair, or its noise expectation; ``offset`` = x - p_i, (P, d)."""
        if self.noise is None:
            return self._noise_free_likelihood(sample, offset)
        total = np.zeros(len(sample))
        for g, weight in enumerate(self.node_weights):
            total += weight * self._noise_free_likelihood(sample, offset - self.node_offsets[sample, g])
        return total

    def confidence(self, sample: NDArray[np.intp], offset: FloatArray) -> FloatArray:
        """lambda_i phi_i(|x - p_i|) per pair, or its noise expectation."""
        if self.noise is None:
            r2 = np.einsum("pa,pa->p", offset, offset)
            with np.errstate(invalid="ignore", divide="ignore"):
                return np.asarray(self.variation[sample] * np.exp(-r2 / self.sigma2[sample]))
        quad = np.einsum("pa,pab,pb->p", offset, self.kernel_precision[sample], offset)
        return np.asarray(self.variation[sample] * self.kernel_scale[sample] * np.exp(-0.5 * quad))


def _pairs(terms: _SampleTerms, queries: FloatArray) -> Iterator[tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]]:
    """Yield (sample index, query index, x - p_sample) for every pair within the sample's radius."""
    lower = queries.min(axis=0)
    upper = queries.max(axis=0)
    radius = terms.radius
    near = terms.active & np.all(
        (terms.points >= lower - radius[:, None]) & (terms.points <= upper + radius[:, None]), axis=1
    )
    candidates = np.flatnonzero(near)
    if len(candidates) == 0:
        return
    query_tree = cKDTree(queries)
    band = np.floor(np.log(radius[candidates] / radius[candidates].min()) / np.log(_BAND_RATIO)).astype(int)
    for b in np.unique(band):
        members = candidates[band == b]
        tree = cKDTree(terms.points[members])
        found = tree.sparse_distance_matrix(query_tree, float(radius[members].max()), output_type="ndarray")
        local, query, dist = found["i"], found["j"], found["v"]
        sample = members[local]
        keep = dist <= radius[sample]
        sample, query = sample[keep], query[keep]
        yield sample, query, queries[query] - terms.points[sample]
