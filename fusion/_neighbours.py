"""Compiled neighbourhood sums of the local fits: Eq. 3's weighted moments per point, without pair lists.

Points are bucketed into uniform grids whose cells are keyed by their linear index over the bounding box
of the first min(d, 3) coordinates, (iz * ny + iy) * nx + ix, and sorted by key, so the cells of one
x-run (fixed iy, iz) hold a contiguous range of the sorted points: a point's candidates within radius r
are (1 + 2r/h)^2 such ranges, found by binary search over the occupied keys once per cell and shared
by the cell's points. Kernel radii vary per point (adaptive sigma_i), so every point is queried in the
grid whose cell size h is within a factor of two of its radius (cell sizes base * 2^L): dense regions
get fine cells and sparse ones coarse cells, and no point scans more than a bounded multiple of its
neighbourhood. Truncation is by radius only: a neighbour j counts iff |p_i - p_j| <= r_i.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

# OpenMP first: numba tries TBB first and warns when the installed TBB is too old (as on Debian's).
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]  # type: ignore[attr-defined]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
# What the kernels need of a Grid: origin, h, axis_order, shape, cell_keys, cell_starts, row_starts.
GridArrays = tuple[FloatArray, float, IntArray, IntArray, IntArray, IntArray, IntArray]

# Cell size over kernel radius in each grid: h / r_i in [_CELL_OVER_RADIUS, 2 * _CELL_OVER_RADIUS).
_CELL_OVER_RADIUS = 0.5
# Share of the points on each side of each axis that may lie outside the grids' box (clamped into edge cells).
_OUTER_SHARE = 1e-3
# k-NN leftovers searched by brute force (each costs O(N)) instead of in yet another grid.
_BRUTE_FORCE_ROWS = 64
# Levels with fewer of the points than this share are searched in the nearest larger level's grid.
_MIN_LEVEL_SHARE = 0.03
# First k-NN cell size over the k-th neighbour distance of N points spread evenly over a square of the box.
_KNN_FIRST_CELL = 1.4
# At most 2^20 cells per grid axis, so that (2^20 + 1)^3 linear keys fit an int64.
_MAX_CELLS_PER_AXIS = 1 << 20
# Cells handed to one parallel task: small enough to balance two to sixteen threads.
_CELLS_PER_TASK = 64


class Grid:
    """Points bucketed into cubic cells of side ``h`` over their first min(d, 3) coordinates.

    Cell keys are linear, (i_slow * n_mid + i_mid) * n_fast + i_fast, with the fast axis the longest of
    the box, and points are sorted by key (``order``), so an x-run of cells (fixed i_mid, i_slow: a "row")
    is a contiguous range of sorted points. ``row_starts[row]`` is the first occupied cell of each row
    where that table is small enough (at most 16 N + 1024 rows), else empty and rows are binary-searched.
    """

    def __init__(self, pts: FloatArray, *, bounds: tuple[FloatArray, FloatArray], h: float) -> None:
        n = pts.shape[0]
        axes = min(pts.shape[1], 3)
        extent = bounds[1] - bounds[0]
        self.h = h
        self.origin = bounds[0]
        self.axis_order = np.argsort(-extent, kind="stable").astype(np.int64)  # fast, mid, slow
        self.shape = (np.floor(extent[self.axis_order] / h).astype(np.int64) + 1) * (self.axis_order < axes) + (
            self.axis_order >= axes
        )
        keys = _cell_keys(pts, self.origin, h, self.axis_order, self.shape)
        self.order: IntArray = np.argsort(keys)
        sorted_keys = keys[self.order]
        first = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]) if n else np.zeros(0, np.int64)
        self.cell_keys: IntArray = sorted_keys[first]
        self.cell_starts: IntArray = np.r_[first, n].astype(np.int64)
        rows = int(self.shape[1] * self.shape[2])
        if rows <= 16 * n + 1024:
            per_row = np.bincount(self.cell_keys // self.shape[0], minlength=rows)
            self.row_starts: IntArray = np.r_[0, np.cumsum(per_row)].astype(np.int64)
        else:
            self.row_starts = np.zeros(0, np.int64)

    def arrays(self) -> GridArrays:
        """The grid as the compiled kernels take it."""
        return self.origin, self.h, self.axis_order, self.shape, self.cell_keys, self.cell_starts, self.row_starts


def bounding_box(pts: FloatArray) -> tuple[FloatArray, FloatArray, float, bool]:
    """The grids' box: lower and upper corners (3,) over the first min(d, 3) coordinates (0 beyond d), max
    |coordinate|, and whether all points coincide.

    The box is that of the points without the 0.1% outermost on each axis, widened by a quarter of its
    size on each side and cut to the points' box: points outside fall into the edge cells (cell indices
    are clamped, which keeps every search exact), so that a few far outliers do not make the cells huge.
    """
    lower, upper = np.zeros(3), np.zeros(3)
    absmax = _bounds(pts, lower, upper)
    coincident = bool((upper == lower).all())
    axes = min(pts.shape[1], 3)
    if pts.shape[0] >= 2000 and not coincident:
        low, high = np.quantile(pts[:, :axes], [_OUTER_SHARE, 1.0 - _OUTER_SHARE], axis=0)
        widen = 0.25 * (high - low)
        core_lower = np.maximum(lower[:axes], low - widen)
        core_upper = np.minimum(upper[:axes], high + widen)
        if (core_upper > core_lower).any():
            lower[:axes], upper[:axes] = core_lower, core_upper
    return lower, upper, absmax, coincident


@njit(cache=True, nogil=True)
def _bounds(pts: FloatArray, lower: FloatArray, upper: FloatArray) -> float:
    n, d = pts.shape
    axes = min(d, 3)
    absmax = 0.0
    for a in range(axes):
        lower[a] = pts[0, a]
        upper[a] = pts[0, a]
    for i in range(n):
        for a in range(d):
            v = pts[i, a]
            absmax = max(absmax, abs(v))
            if a < axes:
                lower[a] = min(lower[a], v)
                upper[a] = max(upper[a], v)
    return absmax


def weighted_covariances(
    pts: FloatArray,
    sigma: FloatArray,
    radius: FloatArray,
    noise: FloatArray | None,
    *,
    query: NDArray[np.bool_] | None = None,
    out: FloatArray | None = None,
    grids: dict[float, Grid] | None = None,
) -> FloatArray:
    """C_i = sum_{|p_ij| <= r_i} phi_ij p_ij p_ij^T (Eq. 3, phi of Eq. 11), or C-bar^xi_i of Eq. 8 with noise.

    pts (N, d), sigma (N,) kernel widths, radius (N,) truncation radii, noise (N, d, d) or None.
    With noise the weights are phi^xi_ij = exp(-(|p_ij|^2 + tr Omega_i + tr Omega_j) / sigma_i^2) (Eq. 7),
    the j = i term is left out, and Omega_i sum_j phi^xi_ij + sum_j phi^xi_ij Omega_j is added (Eq. 8).
    Points with sigma_i = 0 get C_i = 0. Only the rows where ``query`` (N,) is True are computed (all by
    default); they are written into ``out`` (N, d, d) when given. ``grids`` (cell size -> Grid of these
    points) are reused and extended; their cell sizes fix the level ladder. Returns the (N, d, d) matrices.
    """
    n, d = pts.shape
    out = np.zeros((n, d, d)) if out is None else out
    if d == 2:  # a zero third coordinate changes no distance and no sum: use the 3D kernels
        padded_noise = None if noise is None else np.pad(noise, ((0, 0), (0, 1), (0, 1)))
        padded_pts = np.pad(pts, ((0, 0), (0, 1)))
        padded = weighted_covariances(padded_pts, sigma, radius, padded_noise, query=query, grids=grids)
        rows = slice(None) if query is None else query
        out[rows] = padded[rows, :2, :2]
        return out
    active = (sigma > 0) & (radius > 0)
    if query is not None:
        out[query & ~active] = 0.0
        active &= query
    if not active.any():
        return out
    lower, upper, absmax, _ = bounding_box(pts)
    extent = float((upper - lower).max())
    grids = {} if grids is None else grids
    level, sizes = _grid_levels(radius, active, extent, min(grids) if grids else None)
    noise_trace = np.zeros(n) if noise is None else np.ascontiguousarray(np.trace(noise, axis1=1, axis2=2))
    noise_rows = np.zeros((1, d, d)) if noise is None else noise
    # Rounding slack of the box test: coordinates differ from their cell bounds by a few ulps.
    slack = 1e-12 * absmax + 1e-9 * float(radius.max())
    for value, h in sizes.items():
        if h not in grids:
            grids[h] = Grid(pts, bounds=(lower, upper), h=h)
        grid = grids[h]
        order = grid.order
        _accumulate(
            np.ascontiguousarray(pts[order]),
            order,
            level[order] == value,
            np.ascontiguousarray(sigma[order]),
            np.ascontiguousarray(radius[order]),
            np.ascontiguousarray(noise_trace[order]),
            np.ascontiguousarray(noise_rows[order]) if noise is not None else noise_rows,
            noise is not None,
            grid.arrays(),
            slack,
            out,
        )
    return out


def _grid_levels(
    radius: FloatArray, active: NDArray[np.bool_], extent: float, base: float | None
) -> tuple[IntArray, dict[int, float]]:
    """Grid level L of each point (-1 and no grid where inactive) and the cell size h_L of each level in use.

    h_L = base * 2^L (but at least extent / 2^20) with L the smallest level whose cells are at least
    ``_CELL_OVER_RADIUS`` times the point's radius; base (when not given) puts the median radius mid-band,
    a given base (the cell size of grids already built) lets levels reuse them. A level holding
    under ``_MIN_LEVEL_SHARE`` of the points joins the nearest larger one: each grid costs a sort of all N.
    """
    if base is None:
        base = _CELL_OVER_RADIUS * float(np.median(radius[active])) / math.sqrt(2.0)
    level = np.full(radius.shape[0], -1, np.int64)
    raw = np.ceil(np.log2(_CELL_OVER_RADIUS * radius[active] / base)).astype(np.int64)
    if extent > 0:
        raw = np.maximum(raw, math.ceil(math.log2(extent / _MAX_CELLS_PER_AXIS / base)))
    values, counts = np.unique(raw, return_counts=True)
    kept = values[(counts >= _MIN_LEVEL_SHARE * raw.shape[0]) | (counts == counts.max())]
    nearest = kept[np.abs(values[:, None] - kept[None, :]).argmin(axis=1)]
    raw = nearest[np.searchsorted(values, raw)]
    shift = int(kept.min())  # levels counted from 0 so that -1 can mark inactive points
    level[active] = raw - shift
    return level, {int(v) - shift: base * 2.0 ** int(v) for v in kept}


@njit(cache=True, nogil=True)
def _cell_keys(pts: FloatArray, origin: FloatArray, h: float, axis_order: IntArray, shape: IntArray) -> IntArray:
    """Linear cell key (i_slow * n_mid + i_mid) * n_fast + i_fast of every point, (N,)."""
    n, d = pts.shape
    keys = np.empty(n, np.int64)
    for i in range(n):
        key = np.int64(0)
        for p in range(2, -1, -1):
            a = axis_order[p]
            cell = _cell_index(pts[i, a], origin[a], h, shape[p]) if a < d else 0
            key = key * shape[p] + cell
        keys[i] = key
    return keys


@njit(cache=True, inline="always")
def _cell_index(value: float, origin: float, h: float, cells: int) -> int:
    return min(max(math.floor((value - origin) / h), 0), int(cells) - 1)


@njit(cache=True, inline="always")
def _first_cell_at_least(cell_keys: IntArray, row_starts: IntArray, row: np.int64, key: np.int64) -> int:
    """Index of the first occupied cell with a key >= ``key``, ``key`` inside row ``row``."""
    if row_starts.shape[0]:
        lo, hi = row_starts[row], row_starts[row + 1]
    else:
        lo, hi = 0, cell_keys.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if cell_keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    return int(lo)


@njit(cache=True, inline="always")
def _row_ranges(
    first_cell: IntArray,
    last_cell: IntArray,
    shape: IntArray,
    cell_keys: IntArray,
    cell_starts: IntArray,
    row_starts: IntArray,
    ranges: IntArray,
) -> tuple[int, int]:
    """Sorted-point ranges of the occupied rows of the cell box [first_cell, last_cell] (in fast, mid, slow
    order) into ``ranges`` (pairs begin, end); returns (number of ranges, number of points in them)."""
    m = 0
    total = 0
    for i_slow in range(first_cell[2], last_cell[2] + 1):
        for i_mid in range(first_cell[1], last_cell[1] + 1):
            row = i_slow * shape[1] + i_mid
            a0 = _first_cell_at_least(cell_keys, row_starts, row, row * shape[0] + first_cell[0])
            a1 = _first_cell_at_least(cell_keys, row_starts, row, row * shape[0] + last_cell[0] + 1)
            if a1 > a0:
                ranges[2 * m] = cell_starts[a0]
                ranges[2 * m + 1] = cell_starts[a1]
                total += cell_starts[a1] - cell_starts[a0]
                m += 1
    return m, total


@njit(cache=True, inline="always")
def _cell_box(
    lo: FloatArray,
    hi: FloatArray,
    reach: float,
    origin: FloatArray,
    h: float,
    axis_order: IntArray,
    shape: IntArray,
    d: int,
    first_cell: IntArray,
    last_cell: IntArray,
) -> int:
    """Cells (fast, mid, slow order) of the box [lo - reach, hi + reach] (lo, hi per coordinate); returns
    the number of rows in it."""
    for p in range(3):
        a = axis_order[p]
        if a < d:
            first_cell[p] = _cell_index(lo[a] - reach, origin[a], h, shape[p])
            last_cell[p] = _cell_index(hi[a] + reach, origin[a], h, shape[p])
        else:
            first_cell[p] = 0
            last_cell[p] = 0
    return int((last_cell[1] - first_cell[1] + 1) * (last_cell[2] - first_cell[2] + 1))


@njit(cache=True, nogil=True, parallel=True)
def _accumulate(
    spts: FloatArray,
    order: IntArray,
    query: NDArray[np.bool_],
    ssigma: FloatArray,
    sradius: FloatArray,
    strace: FloatArray,
    snoise: FloatArray,
    with_noise: bool,
    grid: GridArrays,
    slack: float,
    out: FloatArray,
) -> None:
    """Write Eq. 3's (or Eq. 8's) sums into ``out[order[s]]`` for every sorted point s with ``query[s]``.

    spts (N, d) etc. are in grid order; each cell's queries share the point ranges of the rows within
    the largest of their radii.
    """
    d = spts.shape[1]
    origin, h, axis_order, shape, cell_keys, cell_starts, row_starts = grid
    n_cells = cell_keys.shape[0]
    n_tasks = (n_cells + _CELLS_PER_TASK - 1) // _CELLS_PER_TASK
    for task in prange(n_tasks):
        acc = np.zeros((d, d))
        lo = np.zeros(d)
        hi = np.zeros(d)
        first_cell = np.zeros(3, np.int64)
        last_cell = np.zeros(3, np.int64)
        ranges = np.empty(0, np.int64)
        near = np.empty(0, np.int64)
        near_d2 = np.empty(0)
        for c in range(task * _CELLS_PER_TASK, min(n_cells, (task + 1) * _CELLS_PER_TASK)):
            begin, end = cell_starts[c], cell_starts[c + 1]
            reach = -1.0
            lo[:] = np.inf
            hi[:] = -np.inf
            for s in range(begin, end):
                if query[s]:
                    reach = max(reach, sradius[s])
                    for a in range(min(d, 3)):
                        lo[a] = min(lo[a], spts[s, a])
                        hi[a] = max(hi[a], spts[s, a])
            if reach < 0:
                continue
            n_rows = _cell_box(lo, hi, reach + slack, origin, h, axis_order, shape, d, first_cell, last_cell)
            if ranges.shape[0] < 2 * n_rows:
                ranges = np.empty(2 * n_rows, np.int64)
            m, total = _row_ranges(first_cell, last_cell, shape, cell_keys, cell_starts, row_starts, ranges)
            if near.shape[0] < total:
                near = np.empty(total, np.int64)
                near_d2 = np.empty(total)
            for s in range(begin, end):
                if not query[s]:
                    continue
                i = order[s]
                if d == 3:
                    count = _candidates_3d(spts, s, ranges, m, sradius[s], near, near_d2)
                    r, sig = sradius[s], ssigma[s]
                    _sums_3d(spts, strace, snoise, with_noise, s, near, near_d2, count, r, sig, acc, out[i])
                else:
                    _sums_nd(spts, strace, snoise, with_noise, s, ranges, m, sradius[s], ssigma[s], acc, out[i])


@njit(cache=True, inline="always")
def _within(d2: float, r: float) -> bool:
    """|p_ij| <= r_i exactly as a KD-tree decides it (on the rounded distance sqrt(d2))."""
    r2 = r * r
    if d2 <= r2 * (1.0 - 1e-12):
        return True
    return d2 <= r2 * (1.0 + 1e-12) and math.sqrt(d2) <= r


@njit(cache=True, inline="always")
def _candidates_3d(
    spts: FloatArray, s: int, ranges: IntArray, m: int, r: float, near: IntArray, near_d2: FloatArray
) -> int:
    """Indices and squared distances of the points of the ranges within about r of point s (branch-free)."""
    x, y, z = spts[s, 0], spts[s, 1], spts[s, 2]
    bound = r * r * (1.0 + 1e-12)
    count = 0
    for t in range(m):
        for j in range(ranges[2 * t], ranges[2 * t + 1]):
            dx, dy, dz = x - spts[j, 0], y - spts[j, 1], z - spts[j, 2]
            d2 = dx * dx + dy * dy + dz * dz
            near[count] = j
            near_d2[count] = d2
            count += d2 <= bound
    return count


@njit(cache=True, inline="always")
def _sums_3d(
    spts: FloatArray,
    strace: FloatArray,
    snoise: FloatArray,
    with_noise: bool,
    s: int,
    near: IntArray,
    near_d2: FloatArray,
    count: int,
    r: float,
    sigma: float,
    noise: FloatArray,
    out: FloatArray,
) -> None:
    """Eq. 3 for sorted point s in 3D, sum_j phi_ij p_ij p_ij^T over its candidates; with noise Eq. 8:
    weights phi^xi_ij (Eq. 7), j = s left out, plus the noise terms (``noise`` is (3, 3) scratch)."""
    inv_sig2 = 1.0 / (sigma * sigma)
    x, y, z, tr = spts[s, 0], spts[s, 1], spts[s, 2], strace[s]
    c0 = c1 = c2 = c3 = c4 = c5 = wsum = 0.0
    if with_noise:
        noise[:, :] = 0.0
    for t in range(count):
        d2 = near_d2[t]
        j = near[t]
        if (with_noise and j == s) or not _within(d2, r):
            continue
        dx, dy, dz = x - spts[j, 0], y - spts[j, 1], z - spts[j, 2]
        if with_noise:
            w = math.exp(-(d2 + tr + strace[j]) * inv_sig2)
            wsum += w
            for a in range(3):
                for b in range(3):
                    noise[a, b] += w * snoise[j, a, b]
        else:
            w = math.exp(-d2 * inv_sig2)
        wx, wy, wz = w * dx, w * dy, w * dz
        c0 += wx * dx
        c1 += wx * dy
        c2 += wx * dz
        c3 += wy * dy
        c4 += wy * dz
        c5 += wz * dz
    out[0, 0], out[0, 1], out[0, 2] = c0, c1, c2
    out[1, 0], out[1, 1], out[1, 2] = c1, c3, c4
    out[2, 0], out[2, 1], out[2, 2] = c2, c4, c5
    if with_noise:
        for a in range(3):
            for b in range(3):
                out[a, b] += noise[a, b] + wsum * snoise[s, a, b]


@njit(cache=True, inline="always")
def _sums_nd(
    spts: FloatArray,
    strace: FloatArray,
    snoise: FloatArray,
    with_noise: bool,
    s: int,
    ranges: IntArray,
    m: int,
    r: float,
    sigma: float,
    acc: FloatArray,
    out: FloatArray,
) -> None:
    """Eq. 3 (or Eq. 8 with noise) for sorted point s in any dimension d (acc is (d, d) scratch)."""
    d = spts.shape[1]
    inv_sig2 = 1.0 / (sigma * sigma)
    acc[:, :] = 0.0
    wsum = 0.0
    for t in range(m):
        for j in range(ranges[2 * t], ranges[2 * t + 1]):
            d2 = 0.0
            for a in range(d):
                d2 += (spts[s, a] - spts[j, a]) ** 2
            if (with_noise and j == s) or not _within(d2, r):
                continue
            w = math.exp(-(d2 + strace[s] + strace[j]) * inv_sig2) if with_noise else math.exp(-d2 * inv_sig2)
            wsum += w
            for a in range(d):
                wa = w * (spts[s, a] - spts[j, a])
                for b in range(d):
                    acc[a, b] += wa * (spts[s, b] - spts[j, b])
                    if with_noise:
                        acc[a, b] += w * snoise[j, a, b]
    for a in range(d):
        for b in range(d):
            out[a, b] = acc[a, b] + wsum * snoise[s, a, b] if with_noise else acc[a, b]


def kth_neighbour_distance(pts: FloatArray, *, k: int, grids: dict[float, Grid] | None = None) -> FloatArray:
    """Distance from every point to its k-th nearest other point (the (k+1)-th counting itself), (N,).

    Needs N >= k + 1. Each point is searched in the ring of cells around its own; the result is final where
    the k-th distance does not exceed the distance to the ring's outer boundary, and the remaining points
    are searched again in a grid of twice the cell size (the first guesses the size from N and the box).
    The grids built are added to ``grids`` (cell size -> Grid) when given, for :func:`weighted_covariances`
    of the same points.
    """
    n, d = pts.shape
    if d == 2:
        pts = np.pad(pts, ((0, 0), (0, 1)))
        d = 3
    lower, upper, absmax, coincident = bounding_box(pts)
    extent = float((upper - lower).max())
    dist = np.zeros(n)
    if coincident:
        return dist
    h = max(_KNN_FIRST_CELL * extent * math.sqrt((k + 1) / (math.pi * n)), extent / _MAX_CELLS_PER_AXIS)
    pending = np.ones(n, np.bool_)
    slack = 1e-12 * absmax
    left = n
    while left > _BRUTE_FORCE_ROWS:
        grid = Grid(pts, bounds=(lower, upper), h=h)
        if grids is not None:
            grids[h] = grid
        order = grid.order
        done = np.zeros(n, np.bool_)
        _kth_distances(
            np.ascontiguousarray(pts[order]),
            order,
            pending[order],
            k,
            grid.arrays(),
            slack,
            dist,
            done,
        )
        pending &= ~done
        left = int(np.count_nonzero(pending))
        # Few points left: a much coarser grid finishes them at once (each grid costs a sort of all N).
        h *= 2.0 if left > n // 100 else 8.0
    if left:
        rows = np.flatnonzero(pending)
        dist[rows] = _brute_force_kth(pts, rows, k)
    return dist


@njit(cache=True, nogil=True, parallel=True)
def _brute_force_kth(pts: FloatArray, rows: IntArray, k: int) -> FloatArray:
    """k-th neighbour distance of the given rows against all points, O(N) each."""
    n, d = pts.shape
    out = np.empty(rows.shape[0])
    for t in prange(rows.shape[0]):
        d2 = np.empty(n)
        i = rows[t]
        for j in range(n):
            acc = 0.0
            for a in range(d):
                acc += (pts[i, a] - pts[j, a]) ** 2
            d2[j] = acc
        out[t] = math.sqrt(np.partition(d2, k)[k])
    return out


@njit(cache=True, nogil=True, parallel=True)
def _kth_distances(
    spts: FloatArray,
    order: IntArray,
    query: NDArray[np.bool_],
    k: int,
    grid: GridArrays,
    slack: float,
    dist: FloatArray,
    done: NDArray[np.bool_],
) -> None:
    """k-th neighbour distance of the sorted points with ``query`` into ``dist[order[s]]``, marking ``done``
    where it is exact: no point outside the 3x3x3 cells around the point's own can be nearer."""
    d = spts.shape[1]
    origin, h, axis_order, shape, cell_keys, cell_starts, row_starts = grid
    n_cells = cell_keys.shape[0]
    n_tasks = (n_cells + _CELLS_PER_TASK - 1) // _CELLS_PER_TASK
    for task in prange(n_tasks):
        best = np.empty(k + 1)
        near_d2 = np.empty(0)
        guess = np.inf
        cell = np.zeros(3, np.int64)
        first_cell = np.zeros(3, np.int64)
        last_cell = np.zeros(3, np.int64)
        ranges = np.empty(18, np.int64)
        for c in range(task * _CELLS_PER_TASK, min(n_cells, (task + 1) * _CELLS_PER_TASK)):
            begin, end = cell_starts[c], cell_starts[c + 1]
            any_query = False
            for s in range(begin, end):
                any_query |= query[s]
            if not any_query:
                continue
            # The ring: every cell whose index differs from this one's by at most 1 on each axis.
            key = cell_keys[c]
            for p in range(3):
                cell[p] = key % shape[p]
                key //= shape[p]
            for p in range(3):
                first_cell[p] = max(cell[p] - 1, 0)
                last_cell[p] = min(cell[p] + 1, shape[p] - 1)
            m, total = _row_ranges(first_cell, last_cell, shape, cell_keys, cell_starts, row_starts, ranges)
            if near_d2.shape[0] < total:
                near_d2 = np.empty(total)
            for s in range(begin, end):
                if not query[s]:
                    continue
                # Collect the candidates within 1.25 times the last point's k-th distance, branch-free (the
                # neighbour's is a good guess); where fewer than k + 1 fall inside, take them all.
                bound = guess * guess * 1.5625
                count = _squared_distances_within(spts, s, ranges, m, bound, near_d2)
                if count <= k:
                    count = _squared_distances_within(spts, s, ranges, m, np.inf, near_d2)
                kth2 = _kth_smallest(near_d2, count, k, best)
                guess = math.sqrt(kth2)
                # Distance from the point to the outside of the ring (infinite where the grid ends).
                margin = np.inf
                for p in range(3):
                    a = axis_order[p]
                    if a >= d:
                        continue
                    if first_cell[p] > 0:
                        margin = min(margin, spts[s, a] - (origin[a] + first_cell[p] * h))
                    if last_cell[p] < shape[p] - 1:
                        margin = min(margin, origin[a] + (last_cell[p] + 1) * h - spts[s, a])
                kth = guess
                if kth <= margin - slack:
                    i = order[s]
                    dist[i] = kth
                    done[i] = True


@njit(cache=True, inline="always")
def _squared_distances_within(
    spts: FloatArray, s: int, ranges: IntArray, m: int, bound: float, near_d2: FloatArray
) -> int:
    """Squared distances from point s to the points of the ranges that are <= bound, into near_d2."""
    d = spts.shape[1]
    x, y, z = spts[s, 0], spts[s, 1], spts[s, 2]
    count = 0
    for t in range(m):
        for j in range(ranges[2 * t], ranges[2 * t + 1]):
            dx, dy, dz = x - spts[j, 0], y - spts[j, 1], z - spts[j, 2]
            d2 = dx * dx + dy * dy + dz * dz
            for a in range(3, d):
                d2 += (spts[s, a] - spts[j, a]) ** 2
            near_d2[count] = d2
            count += d2 <= bound
    return count


@njit(cache=True, inline="always")
def _kth_smallest(values: FloatArray, count: int, k: int, best: FloatArray) -> float:
    """The (k+1)-th smallest of values[:count] (count > k), by insertion into best (k + 1,)."""
    best[:] = np.inf
    for t in range(count):
        v = values[t]
        if v < best[k]:
            q = k
            while q > 0 and best[q - 1] > v:
                best[q] = best[q - 1]
                q -= 1
            best[q] = v
    return float(best[k])
