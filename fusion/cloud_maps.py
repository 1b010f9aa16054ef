"""The likelihood and confidence maps of a fused cloud, from the cells near the queries.

Each cell of a ``CloudSnapshot`` is one sample: position mu_i, kernel sigma_i = the snapshot's kernel_sigma_m
(Eq. 11; the same kernel the cells' statistics use), C-bar_i and lambda_i as the fused cloud computed them
(noise-aware, Eqs. 3, 8).
Only the cells whose kernels can reach the queries' bounding box are turned into fits, so a slice through
a large cloud costs what the cells near it cost.

``noise=True`` also convolves each term with the noise of the fused position (the expected maps of
Eqs. 9-10). The fused covariances are those of cell means, mostly well below the cell size, so this changes
the maps little and costs ~100x more (quadrature per pair, and a reach widened by 3 noise sigmas): it is
off by default.
"""

from __future__ import annotations

from typing import Unpack

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion._validation import as_points
from fusion.fused_cloud import CloudSnapshot, sym6_to_matrices
from fusion.grids import PlaneSlice, SampledMaps, grid_points, plane_points
from fusion.local_fits import DEFAULT_CUTOFF, LocalFits
from fusion.maps import evaluate_maps

FloatArray = NDArray[np.float64]


def snapshot_fits(
    snapshot: CloudSnapshot,
    *,
    cells: NDArray[np.intp] | None = None,
    noise: bool = False,
    cutoff: float = DEFAULT_CUTOFF,
) -> LocalFits:
    """LocalFits of the snapshot's cells (all, or the indices ``cells``), for fusion.likelihood_map & co."""
    index = np.arange(len(snapshot)) if cells is None else np.asarray(cells)
    count = len(index)
    sigma = snapshot.kernel_sigma_m
    variation = snapshot.variation[index].astype(np.float64)
    return LocalFits(
        points=np.ascontiguousarray(snapshot.positions[index]),
        spacing=np.full(count, snapshot.voxel_size),
        sigma=np.full(count, sigma),
        C=sym6_to_matrices(snapshot.local_covariance6[index]),
        variation=variation,
        normals=snapshot.normals[index].astype(np.float64),
        confidence=1.0 - 3.0 * variation,
        degenerate=variation >= 1.0 / 3.0 - 1e-6,
        covariances=sym6_to_matrices(snapshot.covariance6[index]) if noise else None,
        scale=snapshot.scale,
        k=26,
        cutoff=cutoff,
    )


def cells_near(snapshot: CloudSnapshot, lower: ArrayLike, upper: ArrayLike, *, noise: bool = False) -> NDArray[np.intp]:
    """Indices of the cells whose kernels (cutoff * sigma, plus 3 noise sigmas) reach the box [lower, upper]."""
    reach = DEFAULT_CUTOFF * snapshot.kernel_sigma_m
    if noise and len(snapshot):
        reach += 3.0 * float(np.sqrt(snapshot.covariance6[:, [0, 3, 5]].sum(axis=1).max()))
    lo = np.asarray(lower, dtype=np.float64) - reach
    hi = np.asarray(upper, dtype=np.float64) + reach
    inside = np.all((snapshot.positions >= lo) & (snapshot.positions <= hi), axis=1)
    return np.flatnonzero(inside)


def cloud_maps(snapshot: CloudSnapshot, queries: ArrayLike, *, noise: bool = False) -> tuple[FloatArray, FloatArray]:
    """(likelihood F_P, confidence map C_P) at queries (M, 3), Eqs. 5-6 (9-10 with noise) over nearby cells.

    As in the paper, larger C_P means LESS confidence.
    """
    x = as_points(queries, name="queries", min_count=0, dim=3)
    if len(x) == 0 or len(snapshot) == 0:
        return np.zeros(len(x)), np.zeros(len(x))
    cells = cells_near(snapshot, x.min(axis=0), x.max(axis=0), noise=noise)
    if len(cells) == 0:
        return np.zeros(len(x)), np.zeros(len(x))
    return evaluate_maps(snapshot_fits(snapshot, cells=cells, noise=noise), x)


def cloud_maps_on_grid(
    snapshot: CloudSnapshot,
    *,
    lower: ArrayLike,
    upper: ArrayLike,
    resolution: int | tuple[int, int, int],
    noise: bool = False,
) -> SampledMaps:
    """Both maps of the fused cloud on the cell-centred 3D grid of fusion.grid_points; arrays are (*resolution)."""
    points = grid_points(lower, upper, resolution)
    shape = points.shape[:-1]
    likelihood, confidence = cloud_maps(snapshot, points.reshape(-1, 3), noise=noise)
    return SampledMaps(points=points, likelihood=likelihood.reshape(shape), confidence=confidence.reshape(shape))


def cloud_maps_on_plane(snapshot: CloudSnapshot, *, noise: bool = False, **plane: Unpack[PlaneSlice]) -> SampledMaps:
    """Both maps of the fused cloud on a plane slice (``plane``: the keywords of fusion.plane_points); arrays are
    (H, W)."""
    points = plane_points(**plane)
    height, width = points.shape[:2]
    likelihood, confidence = cloud_maps(snapshot, points.reshape(-1, 3), noise=noise)
    return SampledMaps(
        points=points, likelihood=likelihood.reshape(height, width), confidence=confidence.reshape(height, width)
    )
