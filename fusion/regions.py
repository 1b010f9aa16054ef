"""Low-confidence regions of a fused cloud: where the operator should scan next (design.md, "Low-confidence regions").

A cell of a ``CloudSnapshot`` is a candidate of kind

- ``uncertain`` when its confidence 1 - 3 lambda_i is below ``confidence_threshold`` (noisy or non-planar data);
- ``sparse`` when its neighbourhood has too few observations (fewer than ``min_count`` per occupied cell of its
  3x3x3 neighbourhood: a per-cell count would flag every cell that the surface only clips at a corner) or when
  it lies on a hole boundary.

The kinds are independent: a cell can be in one region of each. A cell is on a hole boundary when its
neighbourhood is one-sided: the weighted centroid of the occupied cells of its 3x3x3 neighbourhood (itself
included), projected onto its tangent plane, lies more than ``BOUNDARY_OFFSET_VOXELS`` = 0.35 voxel from where
a complete surface would put it; a cell without neighbours is on a boundary too. Two choices make this hold on
digitised surfaces:

- the reference is the area centroid of the section of the 3x3x3 box by the cell's tangent plane, not the cell's
  own position: the position can sit anywhere in its voxel while the box does not move with it, and for a tilted
  plane the two differ by up to ~0.3 voxel with nothing missing;
- a neighbour weighs the area of its tangent plane inside its voxel, not its fidelity: fidelity counts
  observations, and a strip seen by three frames beside one seen by one would look like an edge (offset 0.375
  voxel at a 3:1 step, where a frame's field of view ends).

A fully observed surface then gives offsets of a few hundredths of a voxel (plus noise); the cells whose voxel a
straight edge crosses give 0.5-1 voxel and the next row 0-0.5, so 0.35 marks a band one to two cells wide.
Outer borders of an open surface (a table's edge) are hole boundaries too: the cloud cannot tell them apart.

Candidates of one kind are grouped into connected components over the 26-neighbourhood of their voxels;
components of fewer than ``min_cells`` cells are dropped. Each region gets a suggested next view (``standoff_m``
along its dominant normal, looking at its centroid) and an expected gain, by which the list is ranked:
area * (1 - mean confidence) for ``uncertain``, area for ``sparse``.

Implementation: the cells' 4x4x4 blocks are hashed and sorted in Morton order, the cells copied in that order,
and each block's cells with their neighbours within one voxel gathered into a 6x6x6 halo, so that the per-cell
pass reads no hash (it runs in parallel); union-find over the candidates is serial. O(cells) per query, plus
O(candidates) for the regions and for matching ids (by voxel key).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from fusion import _cells
from fusion._cells import _bucket  # murmur3's finaliser: the fused cloud's hash, for the tables here too
from fusion._validation import as_fraction, as_non_negative_int, as_positive_float, as_positive_int
from fusion.fused_cloud import CloudSnapshot

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

KINDS = ("uncertain", "sparse")
BOUNDARY_OFFSET_VOXELS = 0.35  # tangential offset of the neighbours' centroid (voxels) beyond which a cell is on a hole
_UNCERTAIN, _SPARSE = 1, 2  # bits of the per-cell flags
_KEY_OFFSET = np.int64(1 << 20)  # cell keys pack 21 bits per axis, offset by 2^20 (``_cells.pack``); checked per query
_KEY_MASK = np.int64((1 << 21) - 1)
_BLOCK_BITS = ~np.int64((3 << 42) | (3 << 21) | 3)
_EMPTY = -1


@dataclass(frozen=True, eq=False)
class Region:
    """A connected group of low-confidence cells of one kind, with a suggested next view.

    centroid (3,): mean position of its cells; bbox_min, bbox_max (3,): bounds of the cell positions.
    cell_count: cells (fused points) in it; area_m2: its area seen along its normal (voxel-sized squares covered
    by its cells projected onto the plane of the normal; a curved region counts less than its surface).
    mean_confidence: mean 1 - 3 lambda of its cells. normal (3,): fidelity-weighted mean of the cell normals,
    unit, facing the sensors. next_view_position (3,) = centroid + standoff * normal, looking at
    next_view_target (3,) = centroid (for a ring around a hole in a curved surface the centroid lies on the
    ring's axis, a little inside the surface). gain: area * (1 - mean_confidence) for ``uncertain``, area for
    ``sparse``. cells (M,): indices into the snapshot, ascending; keys (M,): their packed voxel keys
    (``CloudSnapshot.keys``), which stay valid across snapshots and match regions between queries. Arrays are
    read-only.
    """

    id: int
    kind: str
    centroid: FloatArray
    bbox_min: FloatArray
    bbox_max: FloatArray
    cell_count: int
    area_m2: float
    mean_confidence: float
    normal: FloatArray
    next_view_position: FloatArray
    next_view_target: FloatArray
    gain: float
    cells: IntArray
    keys: IntArray

    @property
    def point_count(self) -> int:
        """Fused points (= cells) in the region."""
        return self.cell_count


def low_confidence_regions(
    snapshot: CloudSnapshot,
    *,
    confidence_threshold: float = 0.7,
    min_count: int = 3,
    min_cells: int = 3,
    standoff_m: float = 0.5,
    previous: Sequence[Region] | None = None,
    match_overlap: float = 0.3,
    max_extent_m: float | None = 0.5,
) -> list[Region]:
    """Regions of low confidence (``uncertain``) and missing data (``sparse``) of a snapshot, best gain first.

    snapshot: the fused cloud (N cells). confidence_threshold in [0, 1]: cells below it are uncertain.
    min_count >= 0: cells whose 3x3x3 neighbourhood has fewer observations per occupied cell are sparse (0 or 1
    turns this off). min_cells >= 1: smaller components are dropped. standoff_m > 0: distance of the suggested
    viewpoint from the centroid. previous: the regions of an earlier query; a region takes the id of
    the previous region of its kind with which it shares the most cells (by voxel key), if their overlap,
    shared / min(cells of either), is >= match_overlap in (0, 1], each previous id going to one region at most
    (the one sharing most cells; ties to the better-ranked). Every other region gets a fresh id above all previous
    ids, in rank order (ids of regions that vanished earlier and are not in ``previous`` can come back).
    max_extent_m: components are cut along a grid of cubes of this size (None: never), so that a region is
    something one view can cover: on noisy room-scale data the low-confidence cells of a whole wall connect.
    Raises ValueError naming the bad parameter.
    """
    if not isinstance(snapshot, CloudSnapshot):
        raise ValueError(f"snapshot must be a CloudSnapshot, got {type(snapshot).__name__}")
    threshold = as_fraction(confidence_threshold, name="confidence_threshold")
    min_count = as_non_negative_int(min_count, name="min_count")
    min_cells = as_positive_int(min_cells, name="min_cells")
    standoff = as_positive_float(standoff_m, name="standoff_m")
    overlap = as_fraction(match_overlap, name="match_overlap", allow_zero=False)
    tile = None if max_extent_m is None else as_positive_float(max_extent_m, name="max_extent_m")
    prior = _as_regions(previous)

    n = len(snapshot)
    if n == 0:
        return _assign_ids([], prior, overlap)
    h = float(snapshot.voxel_size)
    keys = np.ascontiguousarray(snapshot.keys)
    _check_key_layout(keys)
    positions = np.ascontiguousarray(snapshot.positions)
    normals = np.ascontiguousarray(snapshot.normals)
    fidelity = np.ascontiguousarray(snapshot.fidelity)
    variation = np.ascontiguousarray(snapshot.variation)
    block_of, rank_of, masks, base, near = _layout(keys)
    count = np.ascontiguousarray(snapshot.count)
    order, record, flags = _scatter(
        keys, block_of, rank_of, masks, base, positions, count, normals, variation, h, threshold
    )
    _sparse_flags(masks, base, near, record, flags, int(min_count), BOUNDARY_OFFSET_VOXELS)
    candidates = np.flatnonzero(flags)
    parents = _components(candidates, flags, masks, base, near)
    cells = order[candidates].astype(np.int64)
    found: list[Region] = []
    for bit, kind in ((_UNCERTAIN, "uncertain"), (_SPARSE, "sparse")):
        labels, n_labels = _labels(candidates, flags, parents[bit - 1], bit)
        if tile is not None:
            labels, n_labels = _split_into_tiles(labels, positions[cells], tile)
        stats, members, offsets = _component_stats(labels, n_labels, cells, positions, normals, fidelity, variation, h)
        found += _regions_of_kind(kind, stats, members, offsets, min_cells, standoff, snapshot.keys)
    found.sort(key=lambda r: (-r.gain, KINDS.index(r.kind), int(r.keys.min())))
    return _assign_ids(found, prior, overlap)


# --- validation ----------------------------------------------------------------------------------------------------


def _as_regions(previous: Sequence[Region] | None) -> list[Region]:
    if previous is None:
        return []
    if isinstance(previous, Region | str | bytes) or not isinstance(previous, Sequence):
        raise ValueError(f"previous must be a sequence of Region, got {type(previous).__name__}")
    out = list(previous)
    for item in out:
        if not isinstance(item, Region):
            raise ValueError(f"previous must hold Region objects only, got a {type(item).__name__}")
    return out


def _check_key_layout(keys: NDArray[np.int64]) -> None:
    """The kernels decode cell keys themselves (no (N, 3) voxel array): check that they read them as the cloud does."""
    sample = np.ascontiguousarray(keys[:: max(1, len(keys) // 7)])
    mine = ((sample[:, None] >> np.array([42, 21, 0])) & _KEY_MASK) - _KEY_OFFSET
    if not np.array_equal(mine, _cells.unpack(sample)):
        raise RuntimeError("fusion._cells packs cell keys differently from what fusion.regions decodes")


# --- regions and ids -----------------------------------------------------------------------------------------------


def _readonly(array: NDArray[Any]) -> NDArray[Any]:
    array.setflags(write=False)
    return array


def _split_into_tiles(labels: NDArray[np.int32], positions: FloatArray, tile: float) -> tuple[NDArray[np.int32], int]:
    """Labels (K,) of components wider than ``tile`` refined by cubes of edge ``tile`` from the component's
    lower corner; smaller components stay whole; -1 stays -1. New labels are numbered in order of first
    appearance, so the result is deterministic."""
    keys = _tile_keys(labels, positions, tile)
    member = keys >= 0
    if not member.any():
        return labels, 0
    _, first, inverse = np.unique(keys[member], return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    out = np.full(len(labels), -1, np.int32)
    out[member] = rank[inverse.ravel()].astype(np.int32)
    return out, len(first)


@njit(cache=True, nogil=True)
def _tile_keys(labels: NDArray[np.int32], positions: FloatArray, tile: float) -> NDArray[np.int64]:
    """(K,) label << 30 | cube x, y, z (10 bits each, from the component's lower corner); -1 for non-members."""
    n_labels = 0
    for t in range(labels.shape[0]):
        n_labels = max(n_labels, labels[t] + 1)
    lower = np.full((n_labels, 3), np.inf)
    upper = np.full((n_labels, 3), -np.inf)
    for t in range(labels.shape[0]):
        label = labels[t]
        if label >= 0:
            for a in range(3):
                lower[label, a] = min(lower[label, a], positions[t, a])
                upper[label, a] = max(upper[label, a], positions[t, a])
    keys = np.full(labels.shape[0], -1, np.int64)
    for t in range(labels.shape[0]):
        label = labels[t]
        if label < 0:
            continue
        key = np.int64(label) << 30
        wide = (
            upper[label, 0] - lower[label, 0] > tile
            or upper[label, 1] - lower[label, 1] > tile
            or upper[label, 2] - lower[label, 2] > tile
        )
        if wide:
            for a in range(3):
                cube = np.int64(min((positions[t, a] - lower[label, a]) / tile, 1023.0))
                key |= cube << (20 - 10 * a)
        keys[t] = key
    return keys


def _regions_of_kind(
    kind: str,
    stats: FloatArray,
    members: NDArray[np.int64],
    offsets: NDArray[np.int64],
    min_cells: int,
    standoff: float,
    keys: NDArray[np.int64],
) -> list[Region]:
    """Regions of the components with >= min_cells cells, their ids not yet assigned (-1); stats (L, 16) as
    ``_component_stats`` gives them."""
    counts = np.diff(offsets)
    out: list[Region] = []
    for label in np.flatnonzero(counts >= min_cells):
        row = stats[label]
        count = int(counts[label])
        cells = _readonly(members[offsets[label] : offsets[label + 1]].copy())
        centroid = _readonly(row[0:3] / count)
        normal = _readonly(row[12:15].copy())
        area = float(row[10])
        mean_confidence = float(row[11] / count)
        gain = area * (1.0 - mean_confidence) if kind == "uncertain" else area
        out.append(
            Region(
                id=-1,
                kind=kind,
                centroid=centroid,
                bbox_min=_readonly(row[4:7].copy()),
                bbox_max=_readonly(row[7:10].copy()),
                cell_count=count,
                area_m2=area,
                mean_confidence=mean_confidence,
                normal=normal,
                next_view_position=_readonly(centroid + standoff * normal),
                next_view_target=centroid,
                gain=float(gain),
                cells=cells,
                keys=_readonly(keys[cells]),
            )
        )
    return out


def _assign_ids(found: list[Region], previous: list[Region], overlap: float) -> list[Region]:
    """Regions in the order of ``found``, with ids carried over from ``previous`` where they overlap enough."""
    ids: list[int | None] = [None] * len(found)
    for kind in KINDS:
        new = [k for k, region in enumerate(found) if region.kind == kind]
        old = [k for k, region in enumerate(previous) if region.kind == kind]
        if not new or not old:
            continue
        for n_idx, o_idx in _matches([found[k] for k in new], [previous[k] for k in old], overlap):
            ids[new[n_idx]] = previous[old[o_idx]].id
    fresh = max((int(region.id) for region in previous), default=-1) + 1
    out: list[Region] = []
    for k, region in enumerate(found):
        region_id = ids[k]
        if region_id is None:
            region_id, fresh = fresh, fresh + 1
        out.append(replace(region, id=region_id))
    return out


def _matches(new: list[Region], old: list[Region], overlap: float) -> list[tuple[int, int]]:
    """One-to-one (new, old) pairs sharing >= overlap * min(sizes) voxel keys, greedily by shared keys.

    new is in rank order, so ties in shared keys go to the better-ranked new region, then to the earlier old one.
    A key listed by several old regions (they are disjoint when they come from one query) counts for the first.
    """
    old_keys = np.concatenate([np.asarray(region.keys, dtype=np.int64) for region in old])
    old_label = np.repeat(np.arange(len(old), dtype=np.int32), [len(region.keys) for region in old])
    new_keys = np.concatenate([region.keys for region in new])
    new_offsets = np.zeros(len(new) + 1, np.int64)
    np.cumsum([len(region.keys) for region in new], out=new_offsets[1:])
    n_idx, o_idx, shared = _shared_keys(old_keys, old_label, new_keys, new_offsets)
    sizes_new = np.array([region.cell_count for region in new])
    sizes_old = np.array([max(len(region.keys), 1) for region in old])
    enough = shared >= overlap * np.minimum(sizes_new[n_idx], sizes_old[o_idx])
    n_idx, o_idx, shared = n_idx[enough], o_idx[enough], shared[enough]
    out: list[tuple[int, int]] = []
    used_new: set[int] = set()
    used_old: set[int] = set()
    used_ids: set[int] = set()
    for k in np.lexsort((o_idx, n_idx, -shared)):
        a, b = int(n_idx[k]), int(o_idx[k])
        if a in used_new or b in used_old or old[b].id in used_ids:
            continue
        used_new.add(a)
        used_old.add(b)
        used_ids.add(old[b].id)
        out.append((a, b))
    return out


@njit(cache=True, nogil=True)
def _shared_keys(
    old_keys: NDArray[np.int64],
    old_label: NDArray[np.int32],
    new_keys: NDArray[np.int64],
    new_offsets: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """(new region, old region, shared keys) for every pair sharing a key; new region t has the keys
    new_keys[new_offsets[t]:new_offsets[t + 1]], old_keys (M,) belong to old_label (M,)."""
    capacity = 16
    while capacity < 2 * old_keys.shape[0]:
        capacity *= 2
    mask = np.int64(capacity - 1)
    table_keys = np.full(capacity, _EMPTY, np.int64)
    table_label = np.empty(capacity, np.int32)
    for t in range(old_keys.shape[0]):
        key = old_keys[t]
        b = _bucket(key, mask)
        while table_keys[b] != key and table_keys[b] != _EMPTY:
            b = (b + 1) & mask
        if table_keys[b] == _EMPTY:
            table_keys[b], table_label[b] = key, old_label[t]
    n_new = new_offsets.shape[0] - 1
    pairs_new = np.empty(new_keys.shape[0], np.int64)
    pairs_old = np.empty(new_keys.shape[0], np.int64)
    pairs_shared = np.empty(new_keys.shape[0], np.int64)
    hits = np.empty(new_keys.shape[0], np.int32)
    n_pairs = 0
    for t in range(n_new):
        n_hits = 0
        for q in range(new_offsets[t], new_offsets[t + 1]):
            key = new_keys[q]
            b = _bucket(key, mask)
            while table_keys[b] != key and table_keys[b] != _EMPTY:
                b = (b + 1) & mask
            if table_keys[b] == key:
                hits[n_hits] = table_label[b]
                n_hits += 1
        labels = np.sort(hits[:n_hits])
        run = 0
        for q in range(n_hits):
            run += 1
            if q + 1 == n_hits or labels[q + 1] != labels[q]:
                pairs_new[n_pairs], pairs_old[n_pairs], pairs_shared[n_pairs] = t, labels[q], run
                n_pairs += 1
                run = 0
    return pairs_new[:n_pairs].copy(), pairs_old[:n_pairs].copy(), pairs_shared[:n_pairs].copy()


# --- compiled kernels ----------------------------------------------------------------------------------------------
# Layout: the cells' 4x4x4 blocks sorted in Morton order ("ranks"); a block keeps a 64-bit occupancy mask of its
# cells (bit (x & 3) << 4 | (y & 3) << 2 | z & 3) and the compact index of its first cell; a cell's compact index
# is that base plus the occupied bits below its own. Compact arrays hold the cells in that order, so the 26
# neighbours of a cell lie in a few nearby blocks of memory.

_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)
_ONE = np.uint64(1)


def _halo_selection() -> NDArray[np.uint64]:
    """(27,) masks of the cells of block (da, db, dc) ((dx, dy, dz) order) within one voxel of the centre block."""
    out = np.zeros(27, np.uint64)
    for m in range(27):
        d = (m // 9 - 1, (m // 3) % 3 - 1, m % 3 - 1)
        for local in range(64):
            xyz = (local >> 4, (local >> 2) & 3, local & 3)
            if all(v == 3 if e < 0 else v == 0 if e > 0 else True for v, e in zip(xyz, d, strict=True)):
                out[m] |= np.uint64(1) << np.uint64(local)
    return out


_HALO_SELECTION = _halo_selection()


@njit(cache=True, inline="always")
def _popcount(x: np.uint64) -> np.int64:
    x = x - ((x >> _ONE) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return np.int64((x * _H01) >> np.uint64(56))


@njit(cache=True, inline="always")
def _block_key(bx: np.int64, by: np.int64, bz: np.int64) -> np.int64:
    """The key of the first cell of block (bx, by, bz) (offset coordinates / 4): a cell's block key is its key
    with the two low bits of each coordinate cleared."""
    return ((bx << 2) << 42) | ((by << 2) << 21) | (bz << 2)


@njit(cache=True, inline="always")
def _spread3(v: np.int64) -> np.uint64:
    """The 21 low bits of v spread to every third bit."""
    x = np.uint64(v) & np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


@njit(cache=True, nogil=True)
def _find(table: NDArray[np.int64], key: np.int64) -> int:
    """Value stored for ``key`` in an open-addressing table (capacity, 2) of (key, value) rows, or -1."""
    mask = np.int64(table.shape[0] - 1)
    b = _bucket(key, mask)
    while True:
        k = table[b, 0]
        if k == key:
            return int(table[b, 1])
        if k == _EMPTY:
            return -1
        b = (b + 1) & mask


@njit(cache=True, inline="always")
def _coordinate(key: np.int64, axis: int) -> np.int64:
    """Voxel coordinate ``axis`` of a packed key, offset to be non-negative (``_cells.pack``)."""
    return (key >> np.int64(42 - 21 * axis)) & _KEY_MASK


@njit(cache=True, inline="always")
def _local(key: np.int64) -> np.int64:
    """Index 0..63 of the cell in its 4x4x4 block: (x & 3) << 4 | (y & 3) << 2 | z & 3."""
    return ((_coordinate(key, 0) & 3) << 4) | ((_coordinate(key, 1) & 3) << 2) | (_coordinate(key, 2) & 3)


@njit(cache=True, nogil=True)
def _insert_blocks(
    keys: NDArray[np.int64],
    start: int,
    n_blocks: int,
    table: NDArray[np.int64],
    block_keys: NDArray[np.int64],
    occupancy: NDArray[np.uint64],
    block_of: NDArray[np.int32],
) -> tuple[int, int]:
    """Put cells start.. in their blocks (table (capacity, 2) of block key and index, at most half full);
    (next cell, n_blocks): it stops early when a new block would fill the table past half (the caller grows it
    and calls again)."""
    mask = np.int64(table.shape[0] - 1)
    last_key = np.int64(_EMPTY)
    index = -1
    for i in range(start, keys.shape[0]):
        key = keys[i] & _BLOCK_BITS
        if key != last_key:  # consecutive cells often share a block
            b = _bucket(key, mask)
            while table[b, 0] != key and table[b, 0] != _EMPTY:
                b = (b + 1) & mask
            if table[b, 0] == key:
                index = int(table[b, 1])
            else:
                if 2 * (n_blocks + 1) > table.shape[0]:
                    return i, n_blocks
                index = n_blocks
                table[b, 0], table[b, 1] = key, index
                block_keys[index] = key
                n_blocks += 1
            last_key = key
        block_of[i] = index
        occupancy[index] |= _ONE << np.uint64(_local(keys[i]))
    return keys.shape[0], n_blocks


@njit(cache=True, nogil=True)
def _radix_argsort(values: NDArray[np.uint64]) -> NDArray[np.int64]:
    """Stable argsort of (N,) unsigned keys, 8 bits a pass, skipping the high bytes that are zero everywhere."""
    n = values.shape[0]
    top = np.uint64(0)
    for i in range(n):
        top |= values[i]
    order = np.arange(n)
    spare = np.empty(n, np.int64)
    shift = np.uint64(0)
    while shift < np.uint64(64) and (top >> shift) != np.uint64(0):
        counts = np.zeros(257, np.int64)
        for i in range(n):
            counts[((values[order[i]] >> shift) & np.uint64(255)) + np.uint64(1)] += 1
        for d in range(256):
            counts[d + 1] += counts[d]
        for i in range(n):
            digit = (values[order[i]] >> shift) & np.uint64(255)
            spare[counts[digit]] = order[i]
            counts[digit] += 1
        order, spare = spare, order
        shift += np.uint64(8)
    return order


@njit(cache=True, nogil=True)
def _layout(
    keys: NDArray[np.int64],
) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.uint64], NDArray[np.int64], NDArray[np.int32]]:
    """The 4x4x4 blocks of the cells (packed keys (N,)): the block of each cell, numbered by first appearance
    (N,), the Morton rank of each block (B,), and by rank: occupancy masks (B,), compact index of each block's
    first cell (B + 1,) and the ranks of the 27 blocks around each (B, 27) ((dx, dy, dz) order, -1 = none)."""
    n = keys.shape[0]
    capacity = 64
    while capacity < n // 8:
        capacity *= 2
    table = np.full((capacity, 2), _EMPTY, np.int64)
    block_keys = np.empty(capacity // 2, np.int64)
    occupancy = np.zeros(capacity // 2, np.uint64)
    block_of = np.empty(n, np.int32)
    done, n_blocks = _insert_blocks(keys, 0, 0, table, block_keys, occupancy, block_of)
    while done < n:  # the table would pass half full: double it and go on
        capacity *= 2
        table = np.full((capacity, 2), _EMPTY, np.int64)
        grown_keys = np.empty(capacity // 2, np.int64)
        grown_keys[:n_blocks] = block_keys[:n_blocks]
        grown_occupancy = np.zeros(capacity // 2, np.uint64)
        grown_occupancy[:n_blocks] = occupancy[:n_blocks]
        block_keys, occupancy = grown_keys, grown_occupancy
        mask = np.int64(capacity - 1)
        for j in range(n_blocks):
            b = _bucket(block_keys[j], mask)
            while table[b, 0] != _EMPTY:
                b = (b + 1) & mask
            table[b, 0], table[b, 1] = block_keys[j], j
        done, n_blocks = _insert_blocks(keys, done, n_blocks, table, block_keys, occupancy, block_of)

    low = np.full(3, np.int64(1) << 40)  # Morton codes of the block coordinates from the bounding box's corner
    for j in range(n_blocks):
        for a in range(3):
            low[a] = min(low[a], _coordinate(block_keys[j], a) >> 2)
    morton = np.empty(n_blocks, np.uint64)
    for j in range(n_blocks):
        k = block_keys[j]
        morton[j] = (
            (_spread3((_coordinate(k, 0) >> 2) - low[0]) << np.uint64(2))
            | (_spread3((_coordinate(k, 1) >> 2) - low[1]) << _ONE)
            | _spread3((_coordinate(k, 2) >> 2) - low[2])
        )
    ranked = _radix_argsort(morton)
    rank_of = np.empty(n_blocks, np.int32)
    masks = np.empty(n_blocks, np.uint64)
    base = np.zeros(n_blocks + 1, np.int64)
    for r in range(n_blocks):
        j = ranked[r]
        rank_of[j] = r
        masks[r] = occupancy[j]
        base[r + 1] = base[r] + _popcount(occupancy[j])
    for bucket in range(table.shape[0]):  # the table now gives ranks
        if table[bucket, 0] != _EMPTY:
            table[bucket, 1] = rank_of[table[bucket, 1]]
    return block_of, rank_of, masks, base, _near_blocks(ranked, block_keys, masks, table)


@njit(cache=True, nogil=True)
def _near_blocks(
    ranked: NDArray[np.int64],
    block_keys: NDArray[np.int64],
    masks: NDArray[np.uint64],
    table: NDArray[np.int64],
) -> NDArray[np.int32]:
    """(B, 27) ranks of the blocks around each block, by rank ((dx, dy, dz) order, -1 = none); table: block
    key -> rank.

    Only pairs that can hold neighbouring cells are looked up: a cell's neighbours reach the block beside it
    only from the layer of its block that faces it, so a pair is skipped (left -1) when the block looking has
    no cell in that layer; the other block of the pair then finds no cell of it within one voxel either."""
    n_blocks = ranked.shape[0]
    near = np.full((n_blocks, 27), -1, np.int32)
    for r in range(n_blocks):
        k = block_keys[ranked[r]]
        x, y, z = _coordinate(k, 0) >> 2, _coordinate(k, 1) >> 2, _coordinate(k, 2) >> 2
        near[r, 13] = r
        for m in range(13):  # block r + d is found from r, and r from it: each pair is looked up once
            if not masks[r] & _HALO_SELECTION[26 - m]:
                continue
            j = _find(table, _block_key(x + m // 9 - 1, y + (m // 3) % 3 - 1, z + m % 3 - 1))  # a rank
            if j >= 0:
                near[r, m] = j
                near[j, 26 - m] = r
    return near


@njit(cache=True, nogil=True, parallel=True)
def _scatter(
    keys: NDArray[np.int64],
    block_of: NDArray[np.int32],
    rank_of: NDArray[np.int32],
    masks: NDArray[np.uint64],
    base: NDArray[np.int64],
    positions: NDArray[np.float64],
    count: NDArray[np.int32],
    normals: NDArray[np.float32],
    variation: NDArray[np.float32],
    voxel_size: float,
    threshold: float,
) -> tuple[NDArray[np.int32], NDArray[np.float32], NDArray[np.uint8]]:
    """The cells in compact (Morton block) order: snapshot index of each (N,); (N, 8) position in voxel units
    relative to the cell's corner (0:3), weight (3), observations (4), normal (5:8); flags (N,) with the
    uncertain bit (1 - 3 lambda < threshold) set. The weight is the area (voxel^2, at least 0.01) of the cell's
    tangent plane inside its voxel: the surface that a complete scan puts there, whatever the number of
    observations. Reads the snapshot in its own order and writes each cell once."""
    n = keys.shape[0]
    order = np.empty(n, np.int32)
    record = np.empty((n, 8), np.float32)
    flags = np.empty(n, np.uint8)
    inverse = 1.0 / voxel_size
    for i in prange(n):
        key = keys[i]
        r = rank_of[block_of[i]]
        c = base[r] + _popcount(masks[r] & ((_ONE << np.uint64(_local(key))) - _ONE))
        order[c] = i
        f0 = positions[i, 0] * inverse - (_coordinate(key, 0) - _KEY_OFFSET)
        f1 = positions[i, 1] * inverse - (_coordinate(key, 1) - _KEY_OFFSET)
        f2 = positions[i, 2] * inverse - (_coordinate(key, 2) - _KEY_OFFSET)
        n0, n1, n2 = np.float64(normals[i, 0]), np.float64(normals[i, 1]), np.float64(normals[i, 2])
        area = _section(n0, n1, n2, f0, f1, f2, 0.0, 1.0)[0]
        record[c, 0], record[c, 1], record[c, 2], record[c, 3] = f0, f1, f2, max(area, 0.01)
        record[c, 4], record[c, 5], record[c, 6], record[c, 7] = count[i], n0, n1, n2
        flags[c] = _UNCERTAIN if 1.0 - 3.0 * variation[i] < threshold else 0
    return order, record, flags


@njit(cache=True, inline="always")
def _neighbour(
    r: int, x: np.int64, y: np.int64, z: np.int64, masks: NDArray[np.uint64], base: NDArray[np.int64],
    near: NDArray[np.int32],
) -> np.int64:  # fmt: skip
    """Compact index of the cell at block-local voxel (x, y, z) in -1..4 around block rank r, or -1."""
    nb = near[r, ((x >> 2) + 1) * 9 + ((y >> 2) + 1) * 3 + ((z >> 2) + 1)]
    if nb < 0:
        return np.int64(-1)
    bit = np.uint64(((x & 3) << 4) | ((y & 3) << 2) | (z & 3))
    m = masks[nb]
    if not (m >> bit) & _ONE:
        return np.int64(-1)
    return np.int64(base[nb] + _popcount(m & ((_ONE << bit) - _ONE)))


@njit(cache=True, inline="always")
def _half_square(a: float, b: float, t: float, lo: float, hi: float) -> tuple[float, float, float]:
    """Twice the area and 6x the first moments (u, v) of {(u, v) in [lo, hi]^2 : a u + b v <= t}.

    The square is clipped to the half-plane edge by edge (Sutherland-Hodgman) and the shoelace sums are taken
    as the vertices come, so no vertex list is kept."""
    area2 = mu = mv = 0.0
    first_u = first_v = prev_u = prev_v = 0.0
    started = False
    for i in range(4):
        pu = hi if i == 1 or i == 2 else lo  # corners counter-clockwise from (lo, lo)
        pv = hi if i >= 2 else lo
        qu = hi if i == 0 or i == 1 else lo
        qv = hi if i >= 1 and i <= 2 else lo
        fp = a * pu + b * pv - t
        fq = a * qu + b * qv - t
        for emit in range(2):
            if emit == 0:
                if fp > 0:
                    continue
                u, v = pu, pv
            else:
                if (fp <= 0) == (fq <= 0):
                    continue
                s = fp / (fp - fq)
                u, v = pu + s * (qu - pu), pv + s * (qv - pv)
            if started:
                cross = prev_u * v - u * prev_v
                area2 += cross
                mu += (prev_u + u) * cross
                mv += (prev_v + v) * cross
            else:
                first_u, first_v, started = u, v, True
            prev_u, prev_v = u, v
    if started:
        cross = prev_u * first_v - first_u * prev_v
        area2 += cross
        mu += (prev_u + first_u) * cross
        mv += (prev_v + first_v) * cross
    return area2, mu, mv


@njit(cache=True, inline="always")
def _section(
    n0: float, n1: float, n2: float, p0: float, p1: float, p2: float, lo: float, hi: float
) -> tuple[float, float, float, float]:
    """Area and area centroid of the section of the cube [lo, hi]^3 by the plane through p with normal n.

    The section is taken in its projection along the normal's largest axis k: the square [lo, hi]^2 of the other
    two axes within the strip where the plane's x_k stays in [lo, hi] (the difference of two half-planes).
    Projection along an axis scales areas by 1 / |n_k|, so the 2-D centroid lifts back onto the plane.
    Area 0 and the cube's centre when the plane misses the cube or n is not a unit vector."""
    a0, a1, a2 = abs(n0), abs(n1), abs(n2)
    if a0 >= a1 and a0 >= a2:
        k, na, nb, nk, pa, pb, pk = 0, n1, n2, n0, p1, p2, p0
    elif a1 >= a2:
        k, na, nb, nk, pa, pb, pk = 1, n0, n2, n1, p0, p2, p1
    else:
        k, na, nb, nk, pa, pb, pk = 2, n0, n1, n2, p0, p1, p2
    middle = 0.5 * (lo + hi)
    if not abs(nk) > 0.5:
        return 0.0, middle, middle, middle
    d = na * pa + nb * pb + nk * pk
    q1, q2 = d - hi * nk, d - lo * nk  # x_k = (d - na u - nb v) / nk in [lo, hi] <=> na u + nb v between q1 and q2
    high = _half_square(na, nb, max(q1, q2), lo, hi)
    low = _half_square(na, nb, min(q1, q2), lo, hi)
    area2 = high[0] - low[0]
    if not area2 > 1e-12:
        return 0.0, middle, middle, middle
    ca, cb = (high[1] - low[1]) / (3.0 * area2), (high[2] - low[2]) / (3.0 * area2)
    ck = (d - na * ca - nb * cb) / nk
    area = 0.5 * area2 / abs(nk)
    if k == 0:
        return area, ck, ca, cb
    if k == 1:
        return area, ca, ck, cb
    return area, ca, cb, ck


@njit(cache=True, nogil=True, parallel=True)
def _sparse_flags(
    masks: NDArray[np.uint64],
    base: NDArray[np.int64],
    near: NDArray[np.int32],
    record: NDArray[np.float32],
    flags: NDArray[np.uint8],
    min_count: int,
    boundary: float,
) -> None:
    """Set the sparse bit of the compact flags (N,) where the 27-neighbourhood has fewer than min_count
    observations per occupied cell, or is one-sided: the tangential offset of its weighted centroid from the
    centroid that a complete plane would give exceeds ``boundary`` voxels.

    Per block, its cells and the neighbours within one voxel are copied into a 6x6x6 halo of sums, so that a
    cell adds up its 27-neighbourhood without lookups."""
    n_blocks = masks.shape[0]
    limit = boundary * boundary
    chunk = 64
    for first in prange((n_blocks + chunk - 1) // chunk):
        # halo channels: w, w x, w y, w z (x, y, z: position in voxels from the halo's corner), count; an entry
        # holds a cell of block r's neighbourhood when stamp == r, so the halo is never cleared
        halo = np.empty((216, 5))
        stamp = np.full(216, -1, np.int64)
        for r in range(first * chunk, min(n_blocks, (first + 1) * chunk)):
            for m in range(27):
                nb = near[r, m]
                if nb < 0:
                    continue
                full = masks[nb]
                bits = full & _HALO_SELECTION[m]
                ox, oy, oz = m // 9 * 4 - 3, (m // 3) % 3 * 4 - 3, m % 3 * 4 - 3  # block corner in halo cells
                while bits:
                    low = bits & (np.uint64(0) - bits)
                    slot = _popcount(low - _ONE)
                    hx, hy, hz = ox + (slot >> 4), oy + ((slot >> 2) & 3), oz + (slot & 3)
                    h = hx * 36 + hy * 6 + hz
                    j = base[nb] + _popcount(full & (low - _ONE))
                    w = np.float64(record[j, 3])
                    halo[h, 0] = w
                    halo[h, 1] = w * (hx + record[j, 0])
                    halo[h, 2] = w * (hy + record[j, 1])
                    halo[h, 3] = w * (hz + record[j, 2])
                    halo[h, 4] = record[j, 4]
                    stamp[h] = r
                    bits ^= low
            mask = masks[r]
            c = base[r]
            for local in range(64):
                if not (mask >> np.uint64(local)) & _ONE:
                    continue
                cx, cy, cz = (local >> 4) + 1, ((local >> 2) & 3) + 1, (local & 3) + 1
                centre = cx * 36 + cy * 6 + cz
                sw = sx = sy = sz = seen = 0.0
                occupied = 0
                for dx in range(-36, 37, 36):
                    for dy in range(-6, 7, 6):
                        for dz in range(-1, 2):
                            e = centre + dx + dy + dz
                            if stamp[e] != r:
                                continue
                            sw += halo[e, 0]
                            sx += halo[e, 1]
                            sy += halo[e, 2]
                            sz += halo[e, 3]
                            seen += halo[e, 4]
                            occupied += 1
                n0, n1, n2 = np.float64(record[c, 5]), np.float64(record[c, 6]), np.float64(record[c, 7])
                _, g0, g1, g2 = _section(
                    n0, n1, n2, np.float64(record[c, 0]), np.float64(record[c, 1]), np.float64(record[c, 2]), -1.0, 2.0
                )
                o0, o1, o2 = sx / sw - cx - g0, sy / sw - cy - g1, sz / sw - cz - g2
                along = o0 * n0 + o1 * n1 + o2 * n2
                if occupied == 1 or seen < min_count * occupied or o0 * o0 + o1 * o1 + o2 * o2 - along * along > limit:
                    flags[c] |= _SPARSE
                c += 1


@njit(cache=True, inline="always")
def _root(parent: NDArray[np.int32], i: int | np.integer[Any]) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return int(i)


@njit(cache=True, nogil=True)
def _components(
    candidates: NDArray[np.int64],
    flags: NDArray[np.uint8],
    masks: NDArray[np.uint64],
    base: NDArray[np.int64],
    near: NDArray[np.int32],
) -> NDArray[np.int32]:
    """(2, N) union-find parents of the candidates (compact indices (K,), ascending; the other entries are left
    unset) for the uncertain and the sparse bit, joined over the 26-neighbourhood; a root is the lowest cell of
    its component."""
    parent = np.empty((2, flags.shape[0]), np.int32)
    for c in candidates:
        parent[0, c] = c
        parent[1, c] = c
    r, local, k = -1, 0, 0  # block, bit and rank in the block of the last cell reached
    for c in candidates:
        if r < 0 or base[r + 1] <= c:
            while base[r + 1] <= c:
                r += 1
            local, k = -1, -1
        mask = masks[r]
        while k < c - base[r]:  # walk on to the (c - base[r])-th occupied bit of the block
            local += 1
            if (mask >> np.uint64(local)) & _ONE:
                k += 1
        x, y, z = np.int64(local >> 4), np.int64((local >> 2) & 3), np.int64(local & 3)
        f = flags[c]
        for m in range(14, 27):  # the 13 neighbours after the cell in (dx, dy, dz) order: each pair once
            j = _neighbour(r, x + m // 9 - 1, y + (m // 3) % 3 - 1, z + m % 3 - 1, masks, base, near)
            if j < 0:
                continue
            common = f & flags[j]
            for bit in range(2):
                if common & (1 << bit):
                    a, b = _root(parent[bit], c), _root(parent[bit], j)
                    if a != b:
                        parent[bit, max(a, b)] = min(a, b)
    return parent


@njit(cache=True, nogil=True)
def _labels(
    candidates: NDArray[np.int64], flags: NDArray[np.uint8], parent: NDArray[np.int32], bit: int
) -> tuple[NDArray[np.int32], int]:
    """(K,) component label of each candidate with ``bit`` (-1 for the others), numbered in order of their
    lowest cell; and the number of labels."""
    labels = np.full(candidates.shape[0], -1, np.int32)
    label_of_root = np.empty(flags.shape[0], np.int32)  # set at the roots only
    n_labels = 0
    for t in range(candidates.shape[0]):
        c = candidates[t]
        if flags[c] & bit:
            root = _root(parent, c)
            if root == c:
                label_of_root[c] = n_labels
                n_labels += 1
            labels[t] = label_of_root[root]  # root <= c: already numbered
    return labels, n_labels


@njit(cache=True, nogil=True)
def _component_stats(
    labels: NDArray[np.int32],
    n_labels: int,
    cells: NDArray[np.int64],
    positions: NDArray[np.float64],
    normals: NDArray[np.float32],
    fidelity: NDArray[np.float64],
    variation: NDArray[np.float32],
    voxel_size: float,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """Per label (L, 16) of the candidates (snapshot indices ``cells`` (K,)): sum of positions (0:3), count (3),
    bbox min (4:7), max (7:10), projected area (10), sum of confidence (11), unit normal (12:15), fidelity (15);
    and the members, snapshot indices ascending per label: members[offsets[l]:offsets[l + 1]].

    The normal is the fidelity-weighted mean of the cell normals (the plain mean if they cancel, +z if that
    does too). The area is that of the voxel-sized squares that the cells cover when projected along it: what
    a view along the normal sees, counting a noisy surface spread over several layers of cells once."""
    stats = np.zeros((n_labels, 16))
    plain = np.zeros((n_labels, 3))
    stats[:, 4:7] = np.inf
    stats[:, 7:10] = -np.inf
    for t in range(labels.shape[0]):
        lab = labels[t]
        if lab < 0:
            continue
        i = cells[t]
        w = fidelity[i]
        for a in range(3):
            p = positions[i, a]
            stats[lab, a] += p
            stats[lab, 4 + a] = min(stats[lab, 4 + a], p)
            stats[lab, 7 + a] = max(stats[lab, 7 + a], p)
            stats[lab, 12 + a] += w * normals[i, a]
            plain[lab, a] += normals[i, a]
        stats[lab, 3] += 1.0
        stats[lab, 11] += 1.0 - 3.0 * variation[i]
        stats[lab, 15] += w
    basis = np.zeros((n_labels, 2, 3))
    for lab in range(n_labels):
        n0, n1, n2 = stats[lab, 12], stats[lab, 13], stats[lab, 14]
        norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if not norm > 1e-9 * stats[lab, 15]:
            n0, n1, n2 = plain[lab, 0], plain[lab, 1], plain[lab, 2]
            norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if not norm > 1e-6 * stats[lab, 3]:
                n0, n1, n2, norm = 0.0, 0.0, 1.0, 1.0
        n0, n1, n2 = n0 / norm, n1 / norm, n2 / norm
        stats[lab, 12], stats[lab, 13], stats[lab, 14] = n0, n1, n2
        # tangent basis: t1 = n x (the axis least along n), t2 = n x t1
        if abs(n0) <= abs(n1) and abs(n0) <= abs(n2):
            t0, t1, t2 = 0.0, n2, -n1
        elif abs(n1) <= abs(n2):
            t0, t1, t2 = -n2, 0.0, n0
        else:
            t0, t1, t2 = n1, -n0, 0.0
        tn = np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        t0, t1, t2 = t0 / tn, t1 / tn, t2 / tn
        basis[lab, 0, 0], basis[lab, 0, 1], basis[lab, 0, 2] = t0, t1, t2
        basis[lab, 1, 0], basis[lab, 1, 1], basis[lab, 1, 2] = n1 * t2 - n2 * t1, n2 * t0 - n0 * t2, n0 * t1 - n1 * t0
    offsets = np.zeros(n_labels + 1, np.int64)
    for lab in range(n_labels):
        offsets[lab + 1] = offsets[lab] + np.int64(stats[lab, 3])
    members = np.empty(offsets[n_labels], np.int64)
    fill = offsets[:-1].copy()
    capacity = 16
    while capacity < 2 * labels.shape[0]:
        capacity *= 2
    mask = np.int64(capacity - 1)
    seen = np.full(capacity, _EMPTY, np.int64)
    inverse = 1.0 / voxel_size
    for t in range(labels.shape[0]):
        lab = labels[t]
        if lab < 0:
            continue
        i = cells[t]
        members[fill[lab]] = i
        fill[lab] += 1
        count = stats[lab, 3]
        u = v = 0.0
        for a in range(3):
            q = positions[i, a] - stats[lab, a] / count
            u += q * basis[lab, 0, a]
            v += q * basis[lab, 1, a]
        iu = np.int64(np.floor(u * inverse)) + _KEY_OFFSET
        iv = np.int64(np.floor(v * inverse)) + _KEY_OFFSET
        key = (np.int64(lab) << 42) | ((iu & _KEY_MASK) << 21) | (iv & _KEY_MASK)
        b = _bucket(key, mask)
        while seen[b] != key and seen[b] != _EMPTY:
            b = (b + 1) & mask
        if seen[b] == _EMPTY:
            seen[b] = key
            stats[lab, 10] += voxel_size * voxel_size
    for lab in range(n_labels):
        members[offsets[lab] : offsets[lab + 1]].sort()
    return stats, members, offsets
