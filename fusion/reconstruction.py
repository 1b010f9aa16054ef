"""Combining scans with fidelity weights and reconstructing from them: Pauly, Mitra & Guibas 2004, Sec. 6.2.

Section 6.2 (Fig. 9) merges scans by taking the union of their points, each sample carrying a *fidelity
weight* derived from the confidence (Sec. 3.2, Eq. 6; Sec. 4 with noise) that its own scan gives it, and
reconstructs with the weighted least-squares surface of Adamson & Alexa 2003 [AA03], "Approximating and
intersecting surfaces from points". This module holds:

- :func:`merge_scans`: the paper's merge: union of the scans, fidelity weight per sample.
- :func:`fuse_scans`: the same fidelity weights fed to the voxel :class:`fusion.FusedCloud` (a blending merge,
  the alternative the paper contrasts with).
- :func:`wls_project`: the [AA03] projection onto the weighted least-squares surface, with fidelity weights.
- :func:`distance_to_mesh`: point-to-triangle distances to a reference mesh, to measure reconstructions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from fusion._linalg import smallest_eigenpairs
from fusion._validation import as_covariances, as_faces, as_points, as_positive_float, as_positive_int, as_weights
from fusion.fused_cloud import REFERENCE_VARIANCE, CloudSnapshot, FusedCloud
from fusion.local_fits import DEFAULT_CUTOFF, analyze

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_CHUNK_ROWS = 8192
_CHUNK_PAIRS = 4_000_000  # sample pairs per wls_project chunk: ~100 MB of work arrays
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


@dataclass(frozen=True, eq=False)
class MergedScans:
    """The union of several scans with a fidelity weight per sample (Sec. 6.2), arrays of N rows.

    points : (N, 3) the samples of all scans, scan after scan.
    covariances : (N, 3, 3) their noise covariances Omega_i (Sec. 4), or None when no scan had them.
    normals : (N, 3) unit normals of the fits in the sample's own scan (unoriented: largest component > 0).
    confidence : (N,) 1 - d lambda_i (Sec. 3.2) of the sample in its own scan, noise-aware (Eq. 8) with Omega.
    fidelity : (N,) the fidelity weight: ``confidence``, times (1 mm)^2 / (tr Omega_i / 3) when the merge used
        inverse-variance weighting, or all ones for the unweighted union.
    scan : (N,) index of the scan each sample came from.
    """

    points: FloatArray
    covariances: FloatArray | None
    normals: FloatArray
    confidence: FloatArray
    fidelity: FloatArray
    scan: IntArray

    def __len__(self) -> int:
        return len(self.points)


def _check_scans(scans: Sequence[tuple[ArrayLike, ArrayLike | None]]) -> list[tuple[FloatArray, FloatArray | None]]:
    if len(scans) == 0:
        raise ValueError("scans must hold at least one (points, covariances) pair")
    checked: list[tuple[FloatArray, FloatArray | None]] = []
    for index, scan in enumerate(scans):
        if len(scan) != 2:
            raise ValueError(f"scan {index} must be a (points, covariances) pair, got {len(scan)} items")
        pts = as_points(scan[0], name=f"points of scan {index}", dim=3)
        cov = None if scan[1] is None else as_covariances(scan[1], count=len(pts), dim=3)
        checked.append((pts, cov))
    if len({cov is None for _, cov in checked}) > 1:
        raise ValueError("either every scan has covariances or none has")
    return checked


def merge_scans(
    scans: Sequence[tuple[ArrayLike, ArrayLike | None]],
    *,
    fidelity: bool = True,
    inverse_variance: bool = False,
    scale: float = 1.0,
    k: int = 8,
) -> MergedScans:
    """Merge scans as in Sec. 6.2: the union of their samples, each with a fidelity weight.

    Each scan is analysed on its own (:func:`fusion.analyze`, Eqs. 3, 7, 8, 11), so a sample's confidence
    1 - d lambda_i says how well *its own* scan determines the surface there: noise in a scan raises lambda_i
    even when the noise is not in Omega (then Omega only adds the expected part, Eq. 8).

    Parameters
    ----------
    scans : sequence of (points (N_s, 3), covariances (N_s, 3, 3) or None) in one common frame.
    fidelity : weight samples by confidence (True) or give every sample weight 1 (False, the plain union).
    inverse_variance : also multiply the weight by (1 mm)^2 / (tr Omega_i / 3), the weighting of
        :class:`fusion.FusedCloud`; needs covariances with positive trace.
    scale, k : the kernel of the per-scan fits (Eq. 11: sigma_i = scale * eta_i from k neighbours).

    Raises
    ------
    ValueError
        On an empty list, bad shapes, NaN/inf, non-PSD covariances, covariances for some scans only, or
        ``inverse_variance`` without covariances (or with a zero one).
    """
    checked = _check_scans(scans)
    points, covariances, normals, confidence, weights, owner = [], [], [], [], [], []
    for index, (pts, cov) in enumerate(checked):
        fits = analyze(pts, scale=scale, k=k, covariances=cov)
        weight = fits.confidence.copy() if fidelity else np.ones(len(pts))
        if inverse_variance:
            if cov is None:
                raise ValueError("inverse_variance needs covariances for every scan")
            variance = np.trace(cov, axis1=1, axis2=2) / 3.0
            if not (variance > 0).all():
                raise ValueError(f"scan {index} has a covariance with zero trace: no inverse-variance weight")
            weight = weight * (REFERENCE_VARIANCE / variance)
        points.append(pts)
        if cov is not None:
            covariances.append(cov)
        normals.append(fits.normals)
        confidence.append(fits.confidence)
        weights.append(weight)
        owner.append(np.full(len(pts), index, dtype=np.int64))
    return MergedScans(
        points=np.concatenate(points),
        covariances=np.concatenate(covariances) if covariances else None,
        normals=np.concatenate(normals),
        confidence=np.concatenate(confidence),
        fidelity=np.concatenate(weights),
        scan=np.concatenate(owner),
    )


def fuse_scans(
    scans: Sequence[tuple[ArrayLike, ArrayLike]],
    *,
    voxel_size: float,
    fidelity: bool = True,
    scale: float = 1.0,
    k: int = 8,
    viewpoints: Sequence[ArrayLike] | None = None,
) -> CloudSnapshot:
    """Blend scans in a :class:`fusion.FusedCloud` with the per-scan confidences of :func:`merge_scans`.

    Each scan is integrated with ``confidence=`` its own 1 - d lambda_i, so with ``fidelity`` the cloud weights
    an observation by confidence x (1 mm)^2 / (tr Omega / 3) (see :mod:`fusion.fused_cloud`); without, every
    observation weighs 1. Covariances are required (the fused cloud needs a positive noise variance).
    ``viewpoints``: one sensor position (3,) per scan for orienting normals (default: the origin).
    """
    checked = _check_scans(scans)
    if viewpoints is not None and len(viewpoints) != len(checked):
        raise ValueError(f"viewpoints must hold one position per scan ({len(checked)}), got {len(viewpoints)}")
    cloud = FusedCloud(voxel_size, fidelity=fidelity)
    for index, (pts, cov) in enumerate(checked):
        if cov is None:
            raise ValueError("fuse_scans needs covariances for every scan")
        integrate_scan(cloud, pts, cov, scale=scale, k=k, viewpoint=None if viewpoints is None else viewpoints[index])
    return cloud.snapshot()


def integrate_scan(
    cloud: FusedCloud,
    points: ArrayLike,
    covariances: ArrayLike,
    *,
    scale: float = 1.0,
    k: int = 8,
    viewpoint: ArrayLike | None = None,
) -> None:
    """Integrate one scan, points (N, 3) and covariances (N, 3, 3), as one frame with ``confidence=`` its own
    1 - d lambda_i (Sec. 6.2): the step :func:`fuse_scans` repeats per scan, and ``scanfuse batch`` runs on
    the scans of one worker."""
    confidence = analyze(points, scale=scale, k=k, covariances=covariances).confidence
    cloud.integrate(points, covariances, confidence=confidence, viewpoint=viewpoint)


def wls_project(
    points: ArrayLike,
    samples: ArrayLike,
    *,
    normals: ArrayLike | None = None,
    weights: ArrayLike | None = None,
    kernel_width: float,
    iterations: int = 4,
    cutoff: float = DEFAULT_CUTOFF,
) -> FloatArray:
    """Project points onto the weighted least-squares surface of the samples ([AA03]; used in Sec. 6.2, Fig. 9).

    At a point x every sample p_j gets the weight theta_j(x) = w_j exp(-|x - p_j|^2 / h^2), with w_j the
    fidelity weight and h = ``kernel_width``. The local plane passes through the weighted mean a(x) with normal
    n(x): the direction of least weighted spread of the samples about a(x) or, when ``normals`` are given, the
    principal direction of sum theta_j n_j n_j^T (so the normals need no consistent orientation). The point
    moves to x - n^T (x - a) n; this is repeated ``iterations`` times (the [AA03] projection procedure), or
    until no point moves more than 1e-6 h.

    Parameters
    ----------
    points : (M, 3) the points to project.
    samples : (N, 3) the point cloud defining the surface.
    normals : optional (N, 3) sample normals (non-zero rows).
    weights : optional (N,) fidelity weights w_j >= 0, not all zero (default: all ones).
    kernel_width : h > 0 in the units of the points; samples beyond ``cutoff * h`` are ignored.
    iterations : >= 1 projection steps.

    Returns
    -------
    (M, 3) projected points. A point with no sample of positive weight within ``cutoff * h``, or whose plane
    is undefined (all its weighted samples on a line), stays where it is.
    """
    queries = as_points(points, name="points", min_count=0)
    pts = as_points(samples, name="samples")
    if queries.shape[1] != 3 or pts.shape[1] != 3:
        raise ValueError(f"points and samples must have shape (M, 3) and (N, 3), got {queries.shape} and {pts.shape}")
    h = as_positive_float(kernel_width, name="kernel_width")
    iterations = as_positive_int(iterations, name="iterations")
    cutoff = as_positive_float(cutoff, name="cutoff")
    w = np.ones(len(pts)) if weights is None else _as_weights(weights, len(pts))
    nrm = None if normals is None else _as_normals(normals, len(pts))
    keep = w > 0
    pts, w = pts[keep], w[keep]
    nrm = None if nrm is None else nrm[keep]
    # Per-sample moments [1, p, p p^T] (or [1, p, n n^T]) about the samples' centre, summed by one sparse product.
    centre = pts.mean(axis=0)
    rel = pts - centre
    second = rel if nrm is None else nrm
    features = np.column_stack([np.ones(len(pts)), rel, *(second[:, a] * second[:, b] for a, b in _UPPER)])
    tree = cKDTree(rel)
    radius = cutoff * h
    out = queries - centre
    active = np.arange(len(out))
    for _ in range(iterations):
        if not len(active):
            break
        moved = np.empty(len(active), dtype=bool)
        rows_per_chunk = _rows_per_chunk(tree, out[active], radius)
        for start in range(0, len(active), rows_per_chunk):
            rows = active[start : start + rows_per_chunk]
            new = _project_once(out[rows], rel, features, w, tree, h, radius, with_normals=nrm is not None)
            moved[start : start + len(rows)] = np.linalg.norm(new - out[rows], axis=1) > 1e-6 * h
            out[rows] = new
        active = active[moved]
    projected: FloatArray = out + centre
    return projected


def _as_weights(weights: ArrayLike, count: int) -> FloatArray:
    w = as_weights(weights, count=count)
    if not (w > 0).any():
        raise ValueError("weights are all zero: no sample defines the surface")
    return w


def _as_normals(normals: ArrayLike, count: int) -> FloatArray:
    nrm = as_points(normals, name="normals")
    if nrm.shape != (count, 3):
        raise ValueError(f"normals must have shape ({count}, 3) to match samples, got {nrm.shape}")
    length = np.linalg.norm(nrm, axis=1)
    if not (length > 0).all():
        raise ValueError(f"normals must be non-zero; row {int(np.flatnonzero(length <= 0)[0])} is zero")
    unit: FloatArray = nrm / length[:, None]
    return unit


def _rows_per_chunk(tree: cKDTree, queries: FloatArray, radius: float) -> int:
    """Query rows per chunk so that a chunk has about ``_CHUNK_PAIRS`` sample pairs (from 256 probes)."""
    probe = queries[:: max(1, len(queries) // 256)]
    mean = float(np.mean(tree.query_ball_point(probe, radius, return_length=True))) if len(probe) else 0.0
    return max(64, int(_CHUNK_PAIRS / max(mean, 1.0)))


def _project_once(
    x: FloatArray,
    rel: FloatArray,
    features: FloatArray,
    w: FloatArray,
    tree: cKDTree,
    h: float,
    radius: float,
    *,
    with_normals: bool,
) -> FloatArray:
    """One [AA03] step x -> x - n^T (x - a) n for a chunk of queries (M, 3), about the samples' centre."""
    m = len(x)
    pairs = cKDTree(x).sparse_distance_matrix(tree, radius, output_type="ndarray")
    theta = w[pairs["j"]] * np.exp(-((pairs["v"] / h) ** 2))
    moments = csr_matrix((theta, (pairs["i"], pairs["j"])), shape=(m, len(rel))) @ features
    total = moments[:, 0]
    supported = total > 0
    moments = moments / np.where(supported, total, 1.0)[:, None]
    mean = moments[:, 1:4]  # a(x)
    second = np.empty((m, 3, 3))
    for t, (a, b) in enumerate(_UPPER):
        second[:, a, b] = second[:, b, a] = moments[:, 4 + t]
    if with_normals:
        values, vecs = np.linalg.eigh(second)
        normal = vecs[:, :, 2]
        degenerate = values[:, 2] - values[:, 1] <= 1e-6 * np.maximum(values[:, 2], np.finfo(np.float64).tiny)
    else:
        cov = second - mean[:, :, None] * mean[:, None, :]
        _, normal, _, degenerate = smallest_eigenpairs(cov)
    offset = np.einsum("ij,ij->i", mean - x, normal)
    ok = supported & ~degenerate
    out = x.copy()
    out[ok] += offset[ok, None] * normal[ok]
    return out


def distance_to_mesh(points: ArrayLike, vertices: ArrayLike, faces: ArrayLike, *, candidates: int = 8) -> FloatArray:
    """Unsigned distance (M,) from each point to a triangle mesh (vertices (V, 3), faces (F, 3) vertex indices).

    The exact point-to-triangle distance is taken over the triangles incident to the ``candidates`` vertices
    nearest to the point; that is the true distance to the mesh whenever the closest triangle has one of those
    vertices (always the case for points near a reasonably even mesh), and an upper bound otherwise.
    """
    pts = as_points(points, name="points", min_count=0, dim=3)
    verts = as_points(vertices, name="vertices", dim=3)
    candidates = as_positive_int(candidates, name="candidates")
    tri = as_faces(faces, vertex_count=len(verts))
    # Vertex -> incident faces, padded with -1 to the largest valence.
    order = np.argsort(tri.ravel(), kind="stable")
    vertex_of = tri.ravel()[order]
    face_of = order // 3
    valence = np.bincount(vertex_of, minlength=len(verts))
    starts = np.concatenate([[0], np.cumsum(valence)[:-1]])
    slot = np.arange(len(vertex_of)) - starts[vertex_of]
    incident = np.full((len(verts), max(int(valence.max()), 1)), -1, dtype=np.int64)
    incident[vertex_of, slot] = face_of
    tree = cKDTree(verts)
    kq = min(candidates, len(verts))
    out = np.empty(len(pts))
    for start in range(0, len(pts), _CHUNK_ROWS):
        chunk = pts[start : start + _CHUNK_ROWS]
        _, near = tree.query(chunk, k=kq, workers=-1)
        cand = incident[near.reshape(len(chunk), kq)].reshape(len(chunk), -1)
        row, col = np.nonzero(cand >= 0)
        face = cand[row, col]
        d2 = _point_triangle_sq(chunk[row], verts[tri[face, 0]], verts[tri[face, 1]], verts[tri[face, 2]])
        best = np.full(len(chunk), np.inf)
        np.minimum.at(best, row, d2)
        out[start : start + len(chunk)] = np.sqrt(best)
    return out


def _point_triangle_sq(p: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """Squared distance from p to triangle abc, row by row (Ericson, Real-Time Collision Detection, 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(invalid="ignore", divide="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        closest = a + v[:, None] * ab + w[:, None] * ac  # interior
        t_ab = np.clip(np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0), 0.0, 1.0)
        t_ac = np.clip(np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0), 0.0, 1.0)
        t_bc = np.clip(np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0), 0.0, 1.0)
    # Regions outside the triangle in the reverse of Ericson's test order, so that his precedence holds.
    edge_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    closest = np.where(edge_bc[:, None], b + t_bc[:, None] * (c - b), closest)
    closest = np.where(edge_ac[:, None], a + t_ac[:, None] * ac, closest)
    closest = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, closest)
    closest = np.where(edge_ab[:, None], a + t_ab[:, None] * ab, closest)
    closest = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, closest)
    closest = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, closest)
    diff = p - closest
    return _dot(diff, diff)


def _dot(u: FloatArray, v: FloatArray) -> FloatArray:
    out: FloatArray = np.einsum("ij,ij->i", u, v)
    return out
