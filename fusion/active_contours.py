"""Surface reconstruction with geodesic active contours on the likelihood map (Pauly, Mitra & Guibas 2004,
Sec. 6.3, Fig. 10; Caselles, Kimmel & Sapiro 1997, "Geodesic active contours", [CKS97]).

The contour is the zero level set of phi on a regular grid (phi < 0 inside, a signed distance in voxels). It
evolves under the geodesic flow of [CKS97] (their Eq. 17, with the balloon force c):

    phi_t = g |grad phi| (div(grad phi / |grad phi|) + c) + grad g . grad phi,

the gradient descent of the weighted length (area in 3D) int_S g, so the contour settles on the valleys of g,
the ridges of the likelihood F_P (Eqs. 2, 4, 5), while the curvature term keeps it smooth. The stopping
function is g = 1 / (1 + (F_P / F_0)^2): the edge indicator 1 / (1 + |grad I|^2) of [CKS97] with F_P in place
of the image gradient (both are large on the sought boundary); F_0 = a quarter of the median of F_P at the
samples makes g scale-free (independent of the number of points and of the kernel) and about 0.06 on the
samples, against 1 far from them. c > 0 shrinks the contour, c < 0 inflates it (Fig. 10 starts from a circle
inside the curve).

Numerics: upwind differences for the advection and balloon terms (Osher & Sethian), central ones for the
curvature; explicit steps at the CFL limit; updates only on a narrow band |phi| < ``band`` voxels (Adalsteinsson
& Sethian 1995), with phi re-initialised to the signed distance of its inside before the front can leave it.
The evolution stops when fewer than ``tolerance`` voxels change sides between two re-initialisations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from fusion._validation import as_points, as_positive_float, as_positive_int
from fusion.grids import grid_points
from fusion.local_fits import DEFAULT_CUTOFF, LocalFits, analyze, estimate_spacing
from fusion.maps import likelihood_map
from fusion.reconstruction import wls_project

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
InsideFunction = Callable[[FloatArray], ArrayLike]

# F_0 = this share of the median F_P at the samples (see the module docstring).
REFERENCE_SHARE = 0.25
# Largest closing radius (voxels) tried for the automatic initial contour before the convex hull.
_MAX_CLOSING = 16
# Convergence is checked over this much time (voxels at unit speed), so that slow fronts count as moving.
_CHECK_TIME = 10.0
# Least kernel width (voxels) of the final vertex projection: on the merged bunny scans the Chamfer distance to
# bun_zipper (as benchmarks/reconstruct_bunny.py measures it) was lowest for 0.33-0.66 voxel at R = 64 and 128.
PROJECTION_WIDTH = 0.5


@dataclass(frozen=True, eq=False)
class LevelSet:
    """The result of :func:`geodesic_flow`: phi (grid shape, voxels, < 0 inside), the iterations run, whether the
    front stopped moving, and the snapshots of phi taken every ``record_every`` iterations (first: the start)."""

    phi: FloatArray
    iterations: int
    converged: bool
    history: tuple[FloatArray, ...]


@dataclass(frozen=True, eq=False)
class CurveReconstruction:
    """A 2D reconstruction: polylines (each (K, 2), closed ones repeat their first vertex), the grid (H, W, 2)
    the likelihood F_P (H, W) and the stopping function g (H, W) on it, and the evolution."""

    polylines: list[FloatArray]
    grid: FloatArray
    likelihood: FloatArray
    g: FloatArray
    level_set: LevelSet


def stopping_function(likelihood: ArrayLike, *, reference: float) -> FloatArray:
    """g = 1 / (1 + (F / F_0)^2) of a sampled likelihood map F (any shape), F_0 = ``reference`` > 0."""
    f = np.asarray(likelihood, dtype=np.float64)
    if not np.isfinite(f).all() or (f < 0).any():
        raise ValueError("the likelihood must be finite and >= 0")
    f0 = as_positive_float(reference, name="reference")
    g: FloatArray = 1.0 / (1.0 + (f / f0) ** 2)
    return g


def geodesic_flow(
    g: ArrayLike,
    initial: ArrayLike,
    *,
    balloon: float = 0.0,
    iterations: int = 500,
    band: float = 4.0,
    tolerance: float = 1e-3,
    record_every: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> LevelSet:
    """Evolve the contour of the mask ``initial`` under the geodesic flow on ``g`` ([CKS97] Eq. 17, see above).

    Parameters
    ----------
    g : (H, W) or (D, H, W) stopping function in (0, 1], e.g. from :func:`stopping_function`.
    initial : bool array of g's shape, True inside the initial contour (not empty, not everything).
    balloon : c, in voxels per unit time where g = 1; > 0 shrinks, < 0 inflates.
    iterations : at most this many explicit steps.
    band : half-width of the narrow band in voxels (>= 2).
    tolerance : stop when at most this share of the band's voxels changed sides over 10 units of time (in
        which a front at unit speed crosses 10 voxels).
    record_every : keep a copy of phi every this many iterations (for figures).
    progress : called with the fraction of ``iterations`` done, after each one.

    Returns
    -------
    LevelSet with phi on g's grid. The contour may grow past the grid by up to ``band`` voxels (a margin is
    added internally); phi is cropped back to the grid.
    """
    speed = np.asarray(g, dtype=np.float64)
    mask = np.asarray(initial)
    if speed.ndim not in (2, 3):
        raise ValueError(f"g must be a 2D or 3D grid, got shape {speed.shape}")
    if mask.shape != speed.shape or mask.dtype != np.bool_:
        raise ValueError(f"initial must be a bool array of shape {speed.shape}, got {mask.dtype} {mask.shape}")
    if not np.isfinite(speed).all() or (speed <= 0).any() or (speed > 1).any():
        raise ValueError("g must be finite and in (0, 1]")
    if not mask.any() or mask.all():
        raise ValueError("the initial contour is empty: initial must be True somewhere and False somewhere")
    if not np.isfinite(balloon):
        raise ValueError(f"balloon must be finite, got {balloon!r}")
    iterations = as_positive_int(iterations, name="iterations")
    band = as_positive_float(band, name="band")
    if band < 2:
        raise ValueError(f"band must be at least 2 voxels, got {band}")
    every = None if record_every is None else as_positive_int(record_every, name="record_every")
    d = speed.ndim
    pad = math.ceil(band) + 2
    gp = np.pad(speed, pad, mode="edge")
    grad_g = [np.ascontiguousarray(a).ravel() for a in np.gradient(gp)]
    g_flat = gp.ravel()
    strides = [int(np.prod(gp.shape[a + 1 :])) for a in range(d)]
    interior = np.zeros(gp.shape, dtype=bool)
    interior[(slice(1, -1),) * d] = True
    advection = float(sum(np.abs(a).max() for a in grad_g))
    dt = 0.8 * min(1.0 / (2 * d), 1.0 / (advection + abs(balloon) + 1e-12))
    check_every = math.ceil(_CHECK_TIME / dt)
    phi = _signed_distance(np.pad(mask, pad))
    crop = (slice(pad, -pad),) * d
    history = [phi[crop].copy()] if every else []
    cells = np.flatnonzero((np.abs(phi) < band).ravel() & interior.ravel())
    checked = phi < 0
    moved, done, converged = 0.0, 0, False
    while done < iterations:
        flat = phi.ravel()
        rate = _rate(flat, cells, strides, g_flat, grad_g, balloon)
        flat[cells] += dt * rate
        done += 1
        moved += dt * float(np.abs(rate).max(initial=0.0))
        if every and done % every == 0:
            history.append(phi[crop].copy())
        # Re-initialise before the front can reach the edge of the band.
        if moved > 0.5 * band - 0.5:
            phi = _redistance(phi, interior, limit=band + 2.0)
            cells = np.flatnonzero((np.abs(phi) < band).ravel() & interior.ravel())
            moved = 0.0
        if progress is not None:  # each iteration: a cancelled job stops within one
            progress(done / iterations)
        if done % check_every == 0:
            inside = phi < 0
            if not inside.any():
                break
            changed = int(np.count_nonzero(inside != checked))
            checked = inside
            if changed <= tolerance * max(len(cells), 1):
                converged = True
                break
    if progress is not None:
        progress(1.0)
    return LevelSet(phi=phi[crop].copy(), iterations=done, converged=converged, history=tuple(history))


def _rate(
    flat: FloatArray,
    cells: IntArray,
    strides: list[int],
    g: FloatArray,
    grad_g: list[FloatArray],
    balloon: float,
) -> FloatArray:
    """phi_t on the band cells: g kappa |grad phi| + c g |grad phi| + grad g . grad phi (upwind where needed)."""
    u = flat[cells]
    fwd, bwd, cen, second = [], [], [], []
    for s in strides:
        up, down = flat[cells + s], flat[cells - s]
        fwd.append(up - u)
        bwd.append(u - down)
        cen.append(0.5 * (up - down))
        second.append(up - 2.0 * u + down)
    grad2 = sum(c * c for c in cen)
    num = sum(second[a] * (grad2 - cen[a] ** 2) for a in range(len(strides)))
    for a in range(len(strides)):
        for b in range(a + 1, len(strides)):
            sa, sb = strides[a], strides[b]
            mixed = 0.25 * (
                flat[cells + sa + sb] - flat[cells + sa - sb] - flat[cells - sa + sb] + flat[cells - sa - sb]
            )
            num = num - 2.0 * cen[a] * cen[b] * mixed
    gc = g[cells]
    with np.errstate(invalid="ignore", divide="ignore"):
        curvature = np.where(grad2 > 1e-12, num / grad2, 0.0)
    rate = gc * curvature
    for a in range(len(strides)):
        ga = grad_g[a][cells]
        rate += np.minimum(ga, 0.0) * bwd[a] + np.maximum(ga, 0.0) * fwd[a]
    if balloon:
        # u_t + F |grad u| = 0 with F = -c g (Osher-Sethian upwind gradient for the sign of F).
        if balloon < 0:
            norm = np.sqrt(
                sum(np.maximum(b, 0.0) ** 2 + np.minimum(f, 0.0) ** 2 for b, f in zip(bwd, fwd, strict=True))
            )
        else:
            norm = np.sqrt(
                sum(np.minimum(b, 0.0) ** 2 + np.maximum(f, 0.0) ** 2 for b, f in zip(bwd, fwd, strict=True))
            )
        rate += balloon * gc * norm
    out: FloatArray = rate
    return out


def _redistance(phi: FloatArray, interior: BoolArray, *, limit: float) -> FloatArray:
    """phi re-initialised to the signed distance of its zero level set, to sub-voxel accuracy, within ``limit``.

    Each voxel next to a sign change (interior ones only) places the interface at x - phi grad phi / |grad phi|^2
    (one Newton step); every voxel then takes the distance to the interface point of its nearest such voxel
    (the nearest one by scipy's exact EDT with indices), with the sign of phi, clipped to +-``limit``.
    """
    d = phi.ndim
    inside = phi < 0
    front = np.zeros(phi.shape, dtype=bool)
    for axis in range(d):
        lower = [slice(None)] * d
        upper = [slice(None)] * d
        lower[axis], upper[axis] = slice(None, -1), slice(1, None)
        flip = inside[tuple(lower)] != inside[tuple(upper)]
        front[tuple(lower)] |= flip
        front[tuple(upper)] |= flip
    front &= interior
    if not front.any():
        return np.where(inside, -limit, limit)
    where = np.nonzero(front)
    grad = np.stack([np.gradient(phi, axis=a)[where] for a in range(d)], axis=1)
    norm2 = np.einsum("ij,ij->i", grad, grad)
    value = phi[where]
    step = np.where(norm2 > 1e-12, value / np.where(norm2 > 1e-12, norm2, 1.0), 0.0)
    anchor = np.stack(where, axis=1) - step[:, None] * grad
    lookup = np.full(phi.shape, -1, dtype=np.int64)
    lookup[where] = np.arange(len(value))
    nearest = ndimage.distance_transform_edt(~front, return_distances=False, return_indices=True)
    owner = lookup[tuple(nearest)]
    coords = np.indices(phi.shape, dtype=np.float64)
    distance = np.sqrt(sum((coords[a] - anchor[owner, a]) ** 2 for a in range(d)))
    out: FloatArray = np.where(inside, -1.0, 1.0) * np.minimum(distance, limit)
    return out


def _signed_distance(inside: BoolArray) -> FloatArray:
    """Signed distance in voxels to the boundary of ``inside`` (negative inside, zero halfway between voxels)."""
    outside_distance = ndimage.distance_transform_edt(~inside)
    inside_distance = ndimage.distance_transform_edt(inside)
    phi: FloatArray = np.where(inside, 0.5 - inside_distance, outside_distance - 0.5)
    return phi


def reconstruct_curve(
    points: ArrayLike,
    *,
    resolution: int = 200,
    scale: float = 1.5,
    k: int = 8,
    cutoff: float = DEFAULT_CUTOFF,
    initial: InsideFunction | None = None,
    balloon: float = 0.0,
    iterations: int = 2000,
    record_every: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> CurveReconstruction:
    """Reconstruct curves from 2D points (N, 2) by geodesic active contours on F_P (Sec. 6.3, Fig. 10).

    The grid covers the points' bounding box plus 15% on each side, ``resolution`` cells along its longer side.
    ``initial`` maps grid points (H, W, 2) to a bool mask, True inside the initial contour (Fig. 10: a circle in
    the middle, with ``balloon`` < 0 to inflate it); default: the automatic contour of :func:`initial_contour`.
    Returns the zero level set as polylines in the points' coordinates (skimage.measure.find_contours).
    """
    pts = as_points(points, min_count=k + 1)
    if pts.shape[1] != 2:
        raise ValueError(f"reconstruct_curve needs 2D points (N, 2), got {pts.shape}")
    fits = analyze(pts, scale=scale, k=k, cutoff=cutoff)
    grid, voxel = _grid(pts, as_positive_int(resolution, name="resolution"), margin=0.15)
    likelihood = _likelihood_on_grid(fits, grid, voxel)
    g = stopping_function(likelihood, reference=_reference(fits))
    mask = _initial_mask(initial, grid, pts, voxel)
    level = geodesic_flow(g, mask, balloon=balloon, iterations=iterations, record_every=record_every, progress=progress)
    return CurveReconstruction(
        polylines=contour_polylines(level.phi, grid), grid=grid, likelihood=likelihood, g=g, level_set=level
    )


def contour_polylines(phi: ArrayLike, grid: ArrayLike) -> list[FloatArray]:
    """The zero level set of phi (H, W) as polylines (K, 2) in the coordinates of the cell-centred grid (H, W, 2)."""
    from skimage import measure

    field = np.asarray(phi, dtype=np.float64)
    pts = np.asarray(grid, dtype=np.float64)
    if field.ndim != 2 or pts.shape != (*field.shape, 2):
        raise ValueError(f"phi must be (H, W) and grid (H, W, 2), got {field.shape} and {pts.shape}")
    origin = pts[0, 0]
    step = (pts[-1, -1] - origin) / np.maximum(np.array(field.shape) - 1, 1)
    return [origin + line * step for line in measure.find_contours(field, 0.0)]  # type: ignore[no-untyped-call]


def reconstruct_mesh(
    points: ArrayLike,
    *,
    resolution: int = 128,
    scale: float = 1.5,
    k: int = 8,
    cutoff: float = DEFAULT_CUTOFF,
    initial: InsideFunction | None = None,
    balloon: float = 0.0,
    iterations: int = 300,
    project: bool = True,
    progress: Callable[[float], None] | None = None,
) -> tuple[FloatArray, IntArray]:
    """A watertight triangle mesh from a 3D point cloud (N, 3) by geodesic active contours (Sec. 6.3).

    Steps: a grid over the points' bounding box (plus 5%), ``resolution`` cells along its longest side; the
    cloud thinned to one point per cell (the mean of the cell's points, which also averages noise), so that
    eta_i is about a voxel and sigma_i = ``scale`` voxels resolves the likelihood on the grid; the local fits
    and F_P on the cells within reach of the samples (Eqs. 3, 5, 11); the geodesic flow from ``initial`` (default:
    :func:`initial_contour`, a closed shell just outside the samples; ``balloon`` 0 = pure geodesic flow, which
    spans holes in the data with minimal surfaces); the largest inside component; marching cubes
    (skimage.measure.marching_cubes) of its phi, closed at the grid border; with ``project``, each vertex then
    moved onto the weighted least-squares surface of all the input points (:func:`wls_project`, [AA03]), which
    takes the mesh from the grid's accuracy (about 0.4 of a cell) towards the data's. Its kernel width is half a
    voxel, or the samples' median spacing eta (Eq. 11) where they are sparser, so that each kernel holds enough
    samples for a plane. Vertices with no input point within reach (where the flow spanned a hole) stay; the
    connectivity, and so the watertightness, is unchanged.

    ``progress`` is called with the fraction done in [0, 1]. Returns (vertices (V, 3), faces (F, 3)), every edge
    shared by exactly two faces.
    """
    from skimage import measure

    report = progress if progress is not None else (lambda _: None)
    pts = as_points(points, min_count=k + 1)
    if pts.shape[1] != 3:
        raise ValueError(f"reconstruct_mesh needs 3D points (N, 3), got {pts.shape}")
    grid, voxel = _grid(pts, as_positive_int(resolution, name="resolution"), margin=0.05)
    thinned = thin_to_grid(pts, origin=grid[0, 0, 0] - 0.5 * voxel, voxel=voxel)
    if len(thinned) < k + 1:
        raise ValueError(f"only {len(thinned)} occupied cells at resolution {resolution}: too few to fit")
    report(0.02)
    fits = analyze(thinned, scale=scale, k=k, cutoff=cutoff)
    report(0.1)
    likelihood = _likelihood_on_grid(fits, grid, voxel, progress=lambda f: report(0.1 + 0.18 * f))
    g = stopping_function(likelihood, reference=_reference(fits))
    report(0.3)
    mask = _initial_mask(initial, grid, thinned, voxel)
    level = geodesic_flow(g, mask, balloon=balloon, iterations=iterations, progress=lambda f: report(0.3 + 0.6 * f))
    inside = _largest_component(level.phi < 0)
    if not inside.any():
        raise ValueError("the contour vanished: no surface found (try another initial contour or balloon)")
    # Outside the largest component phi is made positive; a closed border layer makes the mesh watertight.
    phi = np.where(inside, level.phi, np.maximum(np.abs(level.phi), 0.5))
    phi = np.pad(phi, 1, constant_values=1.0)
    vertices, faces, _, _ = measure.marching_cubes(phi, level=0.0)  # type: ignore[no-untyped-call]
    world: FloatArray = grid[0, 0, 0] + (vertices - 1.0) * voxel
    if project:
        report(0.95)
        width = max(PROJECTION_WIDTH * voxel, _median_spacing(pts, k=k))
        world = wls_project(world, pts, kernel_width=width, cutoff=cutoff)
    report(1.0)
    return world, faces.astype(np.int64)


def _median_spacing(points: FloatArray, *, k: int, sample: int = 5000) -> float:
    """The median sample spacing eta_i (that of Eq. 11, :func:`estimate_spacing`) over at most ``sample``
    evenly strided points of the cloud."""
    from scipy.spatial import cKDTree

    probes = points[:: max(1, len(points) // sample)]
    return float(np.median(estimate_spacing(probes, k=k, tree=cKDTree(points))))


def thin_to_grid(points: ArrayLike, *, origin: ArrayLike, voxel: float) -> FloatArray:
    """One point per occupied cube of side ``voxel`` (cells from ``origin``): the mean of its points, (M, d)."""
    pts = as_points(points)
    h = as_positive_float(voxel, name="voxel")
    cell = np.floor((pts - np.asarray(origin, dtype=np.float64)) / h).astype(np.int64)
    _, owner, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    owner = owner.ravel()
    sums = np.zeros((len(counts), pts.shape[1]))
    np.add.at(sums, owner, pts)
    out: FloatArray = sums / counts[:, None]
    return out


def initial_contour(points: ArrayLike, grid: ArrayLike, *, voxel: float) -> BoolArray:
    """The automatic initial contour: a solid whose boundary lies about two voxels outside the samples.

    The cells within two voxels of a sample form a shell; gaps in it (holes in the scan, the unseen back of a
    single view) are bridged by closing (dilate R, fill the enclosed cells, erode R) with the smallest R in
    0, 2, 4, 8, 16 voxels for which filling encloses cells (at least a fifth of the shell's count). Where none
    does (an open surface: one view, a hemisphere), the solid is the convex hull of the samples plus the shell.
    Returns a bool mask of the grid's shape (a closed curve in 2D as well).
    """
    pts = as_points(points)
    cells = np.asarray(grid, dtype=np.float64)
    h = as_positive_float(voxel, name="voxel")
    shape = cells.shape[:-1]
    index = np.round((pts - cells.reshape(-1, pts.shape[1])[0]) / h).astype(np.int64)
    index = index[np.all((index >= 0) & (index < np.array(shape)), axis=1)]
    occupied = np.zeros(shape, dtype=bool)
    occupied[tuple(index.T)] = True
    distance = ndimage.distance_transform_edt(~occupied)
    shell = distance <= 2.0
    solid: BoolArray | None = None
    radius = 0
    while radius <= _MAX_CLOSING:
        grown = distance <= 2.0 + radius
        filled = ndimage.binary_fill_holes(grown)
        # Enclosing: filling adds cells that no dilation reached (at least a fifth of the shell's count).
        if (filled & ~grown).sum() >= 0.2 * shell.sum():
            solid = (ndimage.distance_transform_edt(filled) > radius) | ndimage.binary_fill_holes(shell)
            break
        radius = max(2, 2 * radius)
    if solid is None:
        solid = _hull_mask(pts, cells) | shell
    # A one-voxel border stays outside, so that the contour is closed inside the grid.
    border = np.ones(shape, dtype=bool)
    border[(slice(1, -1),) * len(shape)] = False
    solid &= ~border
    out: BoolArray = solid
    return out


def _hull_mask(pts: FloatArray, cells: FloatArray) -> BoolArray:
    """Grid cells inside the convex hull of the points (grid (*S, d) -> bool (*S))."""
    from scipy.spatial import Delaunay

    shape = cells.shape[:-1]
    hull = Delaunay(pts)
    flat = cells.reshape(-1, pts.shape[1])
    inside = np.zeros(len(flat), dtype=bool)
    lower, upper = pts.min(axis=0), pts.max(axis=0)
    box = np.flatnonzero(np.all((flat >= lower) & (flat <= upper), axis=1))
    inside[box] = hull.find_simplex(flat[box]) >= 0
    out: BoolArray = inside.reshape(shape)
    return out


def _initial_mask(initial: InsideFunction | None, grid: FloatArray, pts: FloatArray, voxel: float) -> BoolArray:
    if initial is None:
        return initial_contour(pts, grid, voxel=voxel)
    mask = np.asarray(initial(grid.copy()))
    if mask.shape != grid.shape[:-1] or mask.dtype != np.bool_:
        raise ValueError(f"initial must return a bool mask of shape {grid.shape[:-1]}, got {mask.dtype} {mask.shape}")
    return mask


def _grid(pts: FloatArray, resolution: int, *, margin: float) -> tuple[FloatArray, float]:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = float((hi - lo).max())
    if not span > 0:
        raise ValueError("the points all coincide: no extent to reconstruct")
    lo = lo - margin * span
    hi = hi + margin * span
    voxel = float((hi - lo).max()) / resolution
    shape = [max(4, math.ceil(float(hi[a] - lo[a]) / voxel)) for a in range(len(lo))]
    upper = lo + voxel * np.array(shape)
    return grid_points(lo, upper, shape), voxel


def _likelihood_on_grid(
    fits: LocalFits, grid: FloatArray, voxel: float, *, progress: Callable[[float], None] | None = None
) -> FloatArray:
    """F_P on the grid cells within reach (cutoff * sigma) of a sample; 0 elsewhere (where every term is 0).
    ``progress``: as :func:`fusion.maps.likelihood_map`'s (a 256^3 grid's likelihood took 44 s without a report)."""
    shape = grid.shape[:-1]
    d = grid.shape[-1]
    origin = grid.reshape(-1, d)[0]
    index = np.round((fits.points - origin) / voxel).astype(np.int64)
    index = np.clip(index, 0, np.array(shape) - 1)
    occupied = np.zeros(shape, dtype=bool)
    occupied[tuple(index.T)] = True
    reach = fits.cutoff * float(fits.sigma.max()) / voxel + 1.0
    near = ndimage.distance_transform_edt(~occupied) <= reach
    out = np.zeros(shape)
    out[near] = likelihood_map(fits, grid[near], progress=progress)
    return out


def _reference(fits: LocalFits) -> float:
    at_samples = likelihood_map(fits, fits.points)
    positive = at_samples[at_samples > 0]
    if not len(positive):
        raise ValueError("the likelihood is zero at every sample: nothing to reconstruct")
    return REFERENCE_SHARE * float(np.median(positive))


def _largest_component(inside: BoolArray) -> BoolArray:
    labels, count = ndimage.label(inside)
    if count <= 1:
        return inside
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    out: BoolArray = labels == int(np.argmax(sizes))
    return out
