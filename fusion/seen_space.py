"""The space each frame saw empty: coarse voxels crossed by its rays between the sensor and what it measured.

A fused cloud knows where surfaces are; with this companion layer it also knows where they are not. A voxel is
*seen empty* once a ray passed through it on its way to a measured point (the ray's last voxel-length before the
point is left out, so that noise does not carve the surface's own voxel away); a voxel that is neither seen empty nor
holds fused cells was never observed. Frontiers (known surface or empty space next to space never observed) and
occluded space follow: a hole in the scan borders unobserved space behind it, an object's edge borders seen-empty
space. Voxels are traversed exactly (Amanatides & Woo 1987). A frame casts one ray per voxel its points end in
(as OctoMap's discretised insertion: rays to the same voxel cross nearly the same voxels), so that the rays are
about a voxel apart where they end and no voxel between them is missed, and at most ``max_rays`` of those
(evenly spread), so that the cost per frame is bounded whatever the resolution.

Keys are packed integer voxel coordinates (``fusion._cells.pack``) in an open-addressing hash set.
"""

from __future__ import annotations

import math
import threading

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from fusion import _cells
from fusion._validation import as_positive_float, as_positive_int

EMPTY = np.int64(-1)
DEFAULT_MAX_RAYS = 8192
_MAX_ENDS = 1 << 16  # a frame's points are thinned to this many before their end voxels are found
# the last this many voxel-lengths of a ray before its measured point are not carved
SURFACE_MARGIN_VOXELS = 1.0


@njit(cache=True, inline="always")
def _insert(table: NDArray[np.int64], key: np.int64) -> int:
    """1 when ``key`` was added, 0 when it was there."""
    mask = np.int64(table.shape[0] - 1)
    b = _cells._bucket(key, mask)
    while True:
        k = table[b]
        if k == key:
            return 0
        if k == EMPTY:
            table[b] = key
            return 1
        b = (b + 1) & mask


@njit(cache=True, nogil=True)
def contains(table: NDArray[np.int64], keys: NDArray[np.int64]) -> NDArray[np.bool_]:
    """(N,) whether each key is in the set."""
    mask = np.int64(table.shape[0] - 1)
    out = np.zeros(keys.shape[0], np.bool_)
    for i in range(keys.shape[0]):
        b = _cells._bucket(keys[i], mask)
        while True:
            k = table[b]
            if k == keys[i]:
                out[i] = True
                break
            if k == EMPTY:
                break
            b = (b + 1) & mask
    return out


@njit(cache=True, nogil=True)
def carve_rays(
    origin: NDArray[np.float64],
    ends: NDArray[np.float64],
    voxel: float,
    margin: float,
    table: NDArray[np.int64],
    count: int,
    max_count: int,
) -> tuple[int, int]:
    """Insert every voxel a segment origin -> ends[i] crosses, up to ``margin`` voxels before its end, for rays
    i = 0.. until the set holds ``max_count`` keys (then ray i is not done). Returns (rays done, keys now held)."""
    inv = 1.0 / voxel
    ox, oy, oz = origin[0] * inv, origin[1] * inv, origin[2] * inv  # in voxel units
    for i in range(ends.shape[0]):
        dx, dy, dz = ends[i, 0] * inv - ox, ends[i, 1] * inv - oy, ends[i, 2] * inv - oz
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not length > margin or length == 0.0:
            continue
        t_end = 1.0 - margin / length  # parameter along the segment, 0 at the origin, 1 at the point
        ix, iy, iz = np.int64(math.floor(ox)), np.int64(math.floor(oy)), np.int64(math.floor(oz))
        sx, sy, sz = 1 if dx > 0 else -1, 1 if dy > 0 else -1, 1 if dz > 0 else -1
        tx = ((ix + (sx > 0)) - ox) / dx if dx != 0 else np.inf
        ty = ((iy + (sy > 0)) - oy) / dy if dy != 0 else np.inf
        tz = ((iz + (sz > 0)) - oz) / dz if dz != 0 else np.inf
        ddx = abs(1.0 / dx) if dx != 0 else np.inf
        ddy = abs(1.0 / dy) if dy != 0 else np.inf
        ddz = abs(1.0 / dz) if dz != 0 else np.inf
        while True:
            if count >= max_count:  # full enough: this ray again (inserting is idempotent) once the set grew
                return i, count
            count += _insert(table, _cells.pack(ix, iy, iz))
            if tx <= ty and tx <= tz:
                if tx > t_end:
                    break
                ix += sx
                tx += ddx
            elif ty <= tz:
                if ty > t_end:
                    break
                iy += sy
                ty += ddy
            else:
                if tz > t_end:
                    break
                iz += sz
                tz += ddz
    return ends.shape[0], count


@njit(cache=True, nogil=True)
def _rehash(table: NDArray[np.int64], capacity: int) -> NDArray[np.int64]:
    out = np.full(capacity, EMPTY, np.int64)
    for i in range(table.shape[0]):
        if table[i] != EMPTY:
            _insert(out, table[i])
    return out


def pack_voxels(voxels: NDArray[np.int64]) -> NDArray[np.int64]:
    """(N,) packed keys of (N, 3) integer voxel coordinates (as ``_cells.pack``)."""
    off = voxels + np.int64(_cells._OFFSET)
    return np.ascontiguousarray((off[:, 0] << 42) | (off[:, 1] << 21) | off[:, 2])


def ray_ends(points: NDArray[np.float64], *, voxel: float, max_rays: int) -> NDArray[np.float64]:
    """(R, 3) the points rays are cast to: the first of the points (N, 3) in each voxel (of every n-th point
    when there are more than ``_MAX_ENDS``), at most ``max_rays`` of them, evenly spread."""
    thinned = points[:: max(1, math.ceil(len(points) / _MAX_ENDS))]
    _, first = np.unique(pack_voxels(np.floor(thinned / voxel).astype(np.int64)), return_index=True)
    first.sort()  # image order: an even thinning below spreads over the image
    first = first[:: max(1, math.ceil(len(first) / max_rays))]
    return np.ascontiguousarray(thinned[first])


class SeenSpace:
    """Coarse voxels of ``voxel_size`` metres seen empty by any frame. Thread-safe."""

    def __init__(self, voxel_size: float, *, max_rays: int = DEFAULT_MAX_RAYS, initial_capacity: int = 1 << 14):
        self.voxel_size = as_positive_float(voxel_size, name="voxel_size")
        self.max_rays = as_positive_int(max_rays, name="max_rays")
        self._table = np.full(1 << max(4, int(initial_capacity - 1).bit_length()), EMPTY, np.int64)
        self._count = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return self._count

    @property
    def nbytes(self) -> int:
        return int(self._table.nbytes)

    def carve(self, origin: ArrayLike, points: ArrayLike, *, margin_voxels: float = SURFACE_MARGIN_VOXELS) -> int:
        """Record the voxels between ``origin`` (3,) and each of ``points`` (N, 3), world frame, as seen empty
        (``ray_ends``: one ray per voxel the points end in, at most ``max_rays``), but for the last ``margin_voxels``
        before each point (0 for rays that measured nothing up to the point). Returns how many voxels were new."""
        margin = float(margin_voxels)
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin_voxels must be finite and >= 0, got {margin_voxels}")
        start = np.asarray(origin, dtype=np.float64).reshape(3)
        targets = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not (np.isfinite(start).all() and np.isfinite(targets).all()):
            raise ValueError("carve: the origin and points must be finite")
        if np.abs(targets).max(initial=0.0) / self.voxel_size >= _cells._OFFSET - 1:
            raise ValueError("carve: points lie beyond the voxel grid")
        ends = ray_ends(targets, voxel=self.voxel_size, max_rays=self.max_rays)
        with self._lock:
            before = self._count
            done = 0
            while done < len(ends):
                limit = self._table.shape[0] // 2
                if self._count >= limit:
                    self._table = _rehash(self._table, self._table.shape[0] * 2)
                    limit = self._table.shape[0] // 2
                rays, self._count = carve_rays(
                    start, ends[done:], self.voxel_size, margin, self._table, self._count, limit
                )
                done += rays
            return self._count - before

    def keys(self, *, sort: bool = True) -> NDArray[np.int64]:
        """(M,) packed voxel keys seen empty, sorted (else in the table's order, cheaper)."""
        with self._lock:
            keys = self._table[self._table != EMPTY]
        return np.sort(keys) if sort else keys

    def slots(self) -> NDArray[np.int64]:
        """(S,) the hash table's slots, read-only: the packed keys of ``keys()`` in the table's order and ``EMPTY``
        (-1) in free slots; no copy (what carving adds meanwhile may show). For consumers that skip -1."""
        with self._lock:
            table = self._table.view()
        table.setflags(write=False)
        return table

    def voxels(self) -> NDArray[np.int64]:
        """(M, 3) integer coordinates of the voxels seen empty (voxel = floor(x / voxel_size))."""
        return np.asarray(_cells.unpack(self.keys()))

    def seen_empty(self, voxels: ArrayLike) -> NDArray[np.bool_]:
        """(N,) whether each of ``voxels`` (N, 3) integer coordinates was seen empty."""
        coords = np.asarray(voxels, dtype=np.int64).reshape(-1, 3)
        keys = pack_voxels(coords)
        with self._lock:
            return np.asarray(contains(self._table, keys))
