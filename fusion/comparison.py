"""Comparing surfaces against a point cloud: L(S) = (1/|S|) int_S F_P(x) dx (Pauly, Mitra & Guibas 2004, Sec. 6).

L(S) is the mean of the likelihood map F_P (Eqs. 2, 4, 5; Eqs. 9-10 with noise) over the surface S, "the
likelihood that a point cloud P has been sampled from a surface S": of two candidate surfaces, the one with the
larger L(S) fits the points better. The integral is a quadrature over S: segments of a polyline and triangles
of a mesh are split into pieces no longer than ``step`` (default: a quarter of the median kernel width sigma_i,
so that F_P, which varies on the scale sigma_i, is resolved) and F_P is taken at each piece's centre.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion._validation import as_faces, as_points, as_positive_float, as_weights
from fusion.local_fits import LocalFits
from fusion.maps import likelihood_map

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# Pieces per triangle side are capped, so that a huge triangle cannot ask for an unbounded quadrature.
_MAX_SPLITS = 64


def surface_likelihood(
    fits: LocalFits,
    surface: ArrayLike,
    *,
    faces: ArrayLike | None = None,
    weights: ArrayLike | None = None,
    closed: bool = False,
    step: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> float:
    """L(S) = (1/|S|) int_S F_P(x) dx for the surface S (Sec. 6).

    S is one of
    - a polyline (M, 2) in 2D (``closed=True`` joins the last vertex to the first), or
    - a triangle mesh: vertices (V, 3) with ``faces`` (F, 3) vertex indices, or
    - surface samples (M, d) with ``weights`` (M,) >= 0, their areas (lengths in 2D): L = sum w F / sum w.

    ``step`` (> 0) bounds the quadrature pieces (default: median sigma_i / 4). Returns L(S) >= 0, in the units
    of F_P (it does not depend on the size of S). Raises ValueError on a dimension that does not match the fits,
    bad faces or weights, NaN/inf, or a surface of zero size. ``progress``: as :func:`fusion.maps.likelihood_map`'s,
    over the quadrature points.
    """
    if weights is not None:
        if faces is not None:
            raise ValueError("give faces (a mesh) or weights (surface samples), not both")
        points = as_points(surface, name="surface")
        w = as_weights(weights, count=len(points))
    else:
        points, w = surface_quadrature(surface, faces=faces, closed=closed, step=_step(fits, step))
    if points.shape[1] != fits.dim:
        raise ValueError(f"the surface is {points.shape[1]}-dimensional but the fits are {fits.dim}-dimensional")
    total = float(w.sum())
    if not total > 0:
        raise ValueError("the surface has zero size (length, area or weights)")
    return float(np.dot(w, likelihood_map(fits, points, progress=progress)) / total)


def surface_quadrature(
    surface: ArrayLike, *, faces: ArrayLike | None = None, closed: bool = False, step: float
) -> tuple[FloatArray, FloatArray]:
    """Quadrature of a polyline (M, 2) or of a mesh (vertices (V, 3), faces (F, 3)): (points (Q, d), weights (Q,)).

    Each segment / triangle is split into pieces with sides at most ``step`` (at most 64 per side); the points are
    the pieces' centres and the weights their lengths / areas, so sum(weights) = |S|.
    """
    h = as_positive_float(step, name="step")
    verts = as_points(surface, name="surface")
    if faces is None:
        if verts.shape[1] != 2:
            raise ValueError(f"a polyline must have shape (M, 2), got {verts.shape}; give faces for a 3D mesh")
        return _polyline_quadrature(verts, closed=closed, step=h)
    if verts.shape[1] != 3:
        raise ValueError(f"mesh vertices must have shape (V, 3), got {verts.shape}")
    tri = as_faces(faces, vertex_count=len(verts))
    return _mesh_quadrature(verts, tri, step=h)


def _polyline_quadrature(verts: FloatArray, *, closed: bool, step: float) -> tuple[FloatArray, FloatArray]:
    if len(verts) < 2:
        raise ValueError(f"a polyline needs at least 2 vertices, got {len(verts)}")
    ends = np.roll(verts, -1, axis=0) if closed else verts[1:]
    starts = verts if closed else verts[:-1]
    length = np.linalg.norm(ends - starts, axis=1)
    pieces = np.clip(np.ceil(length / step), 1, None).astype(np.int64)
    owner = np.repeat(np.arange(len(starts)), pieces)
    first = np.cumsum(pieces) - pieces
    t = (np.arange(len(owner)) - first[owner] + 0.5) / pieces[owner]
    points = starts[owner] + t[:, None] * (ends - starts)[owner]
    return points, (length / pieces)[owner]


def _mesh_quadrature(verts: FloatArray, tri: IntArray, *, step: float) -> tuple[FloatArray, FloatArray]:
    a, b, c = verts[tri[:, 0]], verts[tri[:, 1]], verts[tri[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest = np.max(
        np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)]), axis=0
    )
    splits = np.clip(np.ceil(longest / step), 1, _MAX_SPLITS).astype(np.int64)
    points, weights = [], []
    for n in np.unique(splits):
        rows = np.flatnonzero(splits == n)
        bary = _subtriangle_centres(int(n))  # (n^2, 3), each sub-triangle has area / n^2
        pts = np.einsum("sk,fkd->fsd", bary, np.stack([a[rows], b[rows], c[rows]], axis=1))
        points.append(pts.reshape(-1, 3))
        weights.append(np.repeat(area[rows] / n**2, len(bary)))
    return np.concatenate(points), np.concatenate(weights)


def _subtriangle_centres(n: int) -> FloatArray:
    """Barycentric centres of the n^2 congruent sub-triangles of a triangle split n times per side."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    up = i + j <= n - 1
    down = i + j <= n - 2
    u = np.concatenate([(i[up] + 1 / 3) / n, (i[down] + 2 / 3) / n])
    v = np.concatenate([(j[up] + 1 / 3) / n, (j[down] + 2 / 3) / n])
    return np.stack([1 - u - v, u, v], axis=1)


def _step(fits: LocalFits, step: float | None) -> float:
    if step is not None:
        return as_positive_float(step, name="step")
    positive = fits.sigma[fits.sigma > 0]
    if not len(positive):
        raise ValueError("the fits have no positive kernel width; give step")
    return 0.25 * float(np.median(positive))
