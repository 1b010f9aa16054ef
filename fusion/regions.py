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
components of fewer than ``min_cells`` cells are dropped.

Cubes. On noisy room-scale data the low-confidence cells of a whole wall connect, so a component is cut along a
fixed grid of cubes of edge ``max_extent_m`` (floor(max_extent_m / voxel) cells; cube (0, 0, 0) starts at voxel
(0, 0, 0)): the candidates of each cube are labelled on their own ("pieces"), and pieces of one kind whose cells
touch across a cube's face are joined again, the pairs whose union is least wide first (then by their lowest voxel
keys, so the result does not depend on the order in which pieces were found), as long as the union stays within
``max_extent_m`` on every axis. A component narrower than a cube thus comes out whole wherever the grid's faces
run, and a wide one in pieces no wider than a cube. Because a cell's kinds depend only on the cells within one
voxel, a cube's pieces change only when a cell in it or within one voxel of it changes: ``update_regions``
relabels those cubes only and keeps the pieces of the others (and the regions they make up, with their ids).

Each region gets a suggested next view (``standoff_m`` along its dominant normal, looking at its centroid) and an
expected gain, by which the list is ranked: area * (1 - mean confidence) for ``uncertain``, area for ``sparse``.

Implementation: the cells' 4x4x4 blocks are hashed and sorted in Morton order, the cells copied in that order,
and each block's cells with their neighbours within one voxel gathered into a 6x6x6 halo, so that the per-cell
pass reads no hash (it runs in parallel); union-find runs in parallel over runs of blocks, then joins the pairs
between runs, and the regions' statistics run in parallel over regions. O(cells) per query, plus
O(candidates) for the regions and for matching ids (by voxel key, through an array of cells when the earlier
regions' cells still hold their keys); an update costs that for the cells of the cubes
it relabels (and the cells within one voxel of them), plus one O(cells) comparison with the earlier snapshot.
Measured on 1 M cells: docs/BENCHMARKS.md, "Region queries".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numba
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
    max_extent_m: a component wider than this is cut along a fixed grid of cubes of this edge (None: never), so
    that a region is something one view can cover: on noisy room-scale data the low-confidence cells of a whole
    wall connect (module docstring: "Cubes"). Raises ValueError naming the bad parameter.

    A live session asks again and again as its cloud grows: ``update_regions`` gives the same regions and
    relabels only the cubes where something changed.
    """
    if not isinstance(snapshot, CloudSnapshot):
        raise ValueError(f"snapshot must be a CloudSnapshot, got {type(snapshot).__name__}")
    params = _parameters(confidence_threshold, min_count, min_cells, standoff_m, match_overlap, max_extent_m)
    prior = _as_regions(previous)
    state = _query(snapshot, None, params)
    return _assign_ids(list(state.regions), prior, params.overlap, keys=np.ascontiguousarray(snapshot.keys))


def update_regions(
    snapshot: CloudSnapshot,
    state: RegionState | None = None,
    *,
    confidence_threshold: float = 0.7,
    min_count: int = 3,
    min_cells: int = 3,
    standoff_m: float = 0.5,
    match_overlap: float = 0.3,
    max_extent_m: float | None = 0.5,
) -> RegionState:
    """The regions of ``snapshot`` (``RegionState.regions``: exactly those of ``low_confidence_regions`` with the
    same parameters and ``previous=state.regions``), reusing what ``state``, the result of this function on an
    earlier snapshot of the same cloud, found where nothing changed.

    A cell's kinds depend on it and on the cells within one voxel; a cube of the grid along which regions are cut
    (``max_extent_m``) is relabelled when one of its cells, or a cell within one voxel of it, was added or changed
    (position, normal, lambda, observations or weight) since ``state``'s snapshot; the pieces of the other cubes
    are kept, and the pieces of every cube are joined again across the cubes' faces. The cost is that of the
    cubes relabelled plus a pass over all cells to compare them (O(N), a few ms per million cells). Anything
    else (a first query, other parameters, a snapshot that is not a later one of the same cloud: its first
    cells' keys differ) relabels everything. Ids: a region made of the same pieces as one of ``state`` keeps its
    id; the others are matched by shared cells as ``low_confidence_regions`` does with ``previous``; fresh ids
    are never reused within a chain of states. Raises ValueError naming a bad parameter.
    """
    if not isinstance(snapshot, CloudSnapshot):
        raise ValueError(f"snapshot must be a CloudSnapshot, got {type(snapshot).__name__}")
    if state is not None and not isinstance(state, RegionState):
        raise ValueError(f"state must be a RegionState or None, got {type(state).__name__}")
    params = _parameters(confidence_threshold, min_count, min_cells, standoff_m, match_overlap, max_extent_m)
    return _query(snapshot, state, params)


_NO_CUBES = (np.empty(0, np.int32), np.empty(0, np.uint8), np.empty(0, np.int64), np.full((64, 2), _EMPTY, np.int64))


@dataclass(frozen=True)
class _Parameters:
    threshold: float
    min_count: int
    min_cells: int
    standoff: float
    overlap: float
    tile: float | None


def _parameters(
    confidence_threshold: float,
    min_count: int,
    min_cells: int,
    standoff_m: float,
    match_overlap: float,
    max_extent_m: float | None,
) -> _Parameters:
    return _Parameters(
        threshold=as_fraction(confidence_threshold, name="confidence_threshold"),
        min_count=as_non_negative_int(min_count, name="min_count"),
        min_cells=as_positive_int(min_cells, name="min_cells"),
        standoff=as_positive_float(standoff_m, name="standoff_m"),
        overlap=as_fraction(match_overlap, name="match_overlap", allow_zero=False),
        tile=None if max_extent_m is None else as_positive_float(max_extent_m, name="max_extent_m"),
    )


class _Piece(NamedTuple):  # a tuple: made ~10,000 times a query, where a frozen dataclass costs ~2 us each
    """The candidates of one kind in one cube that connect within it: (16,) stats as ``_component_stats`` gives
    them, members (M,) snapshot indices ascending, the lowest of their keys, and their Region (id -1) when they
    have at least ``min_cells`` cells."""

    kind: int
    tile: int
    stats: FloatArray
    members: IntArray
    min_key: int
    region: Region | None


@dataclass(frozen=True, eq=False)
class _Columns:
    """The pieces as arrays, by id ascending: ids (P,), boxes (P, 6) (min xyz, max xyz), lowest keys (P,), and
    whether each is a region by itself (P,) (at least ``min_cells`` cells)."""

    ids: IntArray
    boxes: FloatArray
    min_keys: IntArray
    whole: NDArray[np.bool_]

    @staticmethod
    def empty() -> _Columns:
        return _Columns(np.empty(0, np.int64), np.empty((0, 6)), np.empty(0, np.int64), np.empty(0, np.bool_))

    def without(self, removed: list[int]) -> _Columns:
        keep = ~np.isin(self.ids, np.asarray(removed, np.int64))
        return _Columns(self.ids[keep], self.boxes[keep], self.min_keys[keep], self.whole[keep])

    def plus(self, other: _Columns) -> _Columns:  # other's ids are all above these
        return _Columns(
            np.concatenate([self.ids, other.ids]),
            np.concatenate([self.boxes, other.boxes]),
            np.concatenate([self.min_keys, other.min_keys]),
            np.concatenate([self.whole, other.whole]),
        )


@dataclass(frozen=True, eq=False)
class RegionState:
    """The result of ``update_regions``: ``regions`` (best gain first, ids assigned) and what the next call reuses.

    relabelled_cells: cells this call labelled afresh (those of the cubes it relabelled, all cells for a first
    call); cells: the snapshot's. Treat the rest as private; a state is never changed by later calls."""

    regions: tuple[Region, ...]
    relabelled_cells: int
    cells: int
    _keys: NDArray[np.int64] = field(repr=False)  # the snapshot's cell keys (read-only, shared with it)
    _fingerprints: NDArray[np.uint64] = field(repr=False)  # (N,) a hash of what each cell's kinds read
    _voxel_size: float = field(repr=False)
    _params: _Parameters | None = field(repr=False)
    _pieces: dict[int, _Piece] = field(repr=False)
    _tile_pieces: dict[int, tuple[int, ...]] = field(repr=False)
    _columns: _Columns = field(repr=False)
    _cubes: tuple[NDArray[Any], ...] = field(repr=False)  # _tile_layout's, in its arguments' order
    _piece_of: NDArray[np.int32] = field(repr=False)  # (2, N): the piece of each cell per kind, -1 for none
    _joined: dict[frozenset[int], Region] = field(repr=False)  # regions of several pieces (id -1), by pieces
    _pairs: NDArray[np.int64] = field(repr=False)  # (E, 2) ids of pieces of one kind touching across a face
    _named: dict[frozenset[int], Region] = field(repr=False)  # the regions given, with their ids, by pieces
    _next_piece: int = field(repr=False)
    _next_id: int = field(repr=False)


def _query(snapshot: CloudSnapshot, state: RegionState | None, params: _Parameters) -> RegionState:
    """Pieces per cube (reusing ``state``'s where nothing changed), joined across faces into regions, ids given."""
    n = len(snapshot)
    h = float(snapshot.voxel_size)
    keys = np.ascontiguousarray(snapshot.keys)
    if n:
        _check_key_layout(keys)
    edge = 0 if params.tile is None else max(1, int(np.floor(params.tile / h + 1e-9)))  # cube edge, cells
    fingerprints = _fingerprints(*_bits(snapshot))
    before = state._keys if state is not None else None
    reuse = (
        state is not None
        and before is not None
        and state._params == params
        and state._voxel_size == h
        and len(before) <= n
        and np.array_equal(before, keys[: len(before)])
    )
    known = state._cubes if reuse and state is not None else _NO_CUBES
    tile_of, tile_keys, border, table = _tile_layout(keys, edge, *known)
    if reuse and state is not None and before is not None:
        dirty = _dirty_tiles(state._fingerprints, fingerprints, tile_of, border, len(tile_keys), tile_keys, table)
        if not dirty.any():  # nothing changed (then no cell was added either): the same regions
            return replace(state, relabelled_cells=0)
        pieces, tile_pieces, columns = dict(state._pieces), dict(state._tile_pieces), state._columns
        piece_of = np.full((2, n), -1, np.int32)
        piece_of[:, : len(before)] = state._piece_of
        next_piece, joined_before = state._next_piece, state._joined
    else:
        dirty = np.ones(len(tile_keys), np.bool_)
        pieces, tile_pieces, columns = {}, {}, _Columns.empty()
        piece_of = np.full((2, n), -1, np.int32)
        next_piece, joined_before = 0, {}
    removed: list[int] = []
    for t in np.flatnonzero(dirty):
        for pid in tile_pieces.pop(int(tile_keys[t]), ()):
            del pieces[pid]
            removed.append(pid)
    relabelled = 0
    pairs = state._pairs if reuse and state is not None else np.empty((0, 2), np.int64)
    if dirty.any():
        if dirty.all():
            subset, inner = None, None
            relabelled = n
        else:
            subset, inner = _subset(tile_of, border, dirty, tile_keys, table)
            relabelled = int(inner.sum())
        piece_of[:, subset[inner] if subset is not None and inner is not None else slice(None)] = -1
        next_piece, added = _label_pieces(
            snapshot, subset, inner, tile_of, tile_keys, params, pieces, tile_pieces, piece_of, next_piece
        )
        columns = columns.without(removed).plus(added)
        if params.tile is not None:  # pairs of touching pieces: those of the pieces kept, then the new ones'
            pairs = pairs[~np.isin(pairs, np.asarray(removed, np.int64)).any(axis=1)]
            scan = np.arange(n, dtype=np.int64) if subset is None else subset
            pairs = np.unique(np.concatenate([pairs, _touching_pieces(keys, piece_of, tile_of, border, scan)]), axis=0)
    found, identities, lowest = _join(snapshot, pieces, columns, pairs, params, joined_before)
    gains = np.array([region.gain for region in found])
    kinds = np.array([region.kind == KINDS[1] for region in found])
    order = np.lexsort((lowest, kinds, -gains)).tolist()  # best gain first, then uncertain, then lowest key
    found, identities = [found[k] for k in order], [identities[k] for k in order]
    named = state._named if reuse and state is not None else {}
    kept = {k: named[key] for k, key in enumerate(identities) if key in named}
    first_fresh = state._next_id if state is not None else 0
    prior = list(state.regions) if state is not None else []
    regions = _assign_ids(found, prior, params.overlap, kept=kept, fresh=first_fresh, keys=keys)
    return RegionState(
        regions=tuple(regions),
        relabelled_cells=relabelled,
        cells=n,
        _keys=keys,
        _fingerprints=fingerprints,
        _voxel_size=h,
        _params=params,
        _pieces=pieces,
        _tile_pieces=tile_pieces,
        _columns=columns,
        _cubes=(tile_of, border, tile_keys, table),
        _piece_of=piece_of,
        _pairs=pairs,
        _joined={key: region for key, region in zip(identities, found, strict=True) if len(key) > 1},
        _named=dict(zip(identities, regions, strict=True)),
        _next_piece=next_piece,
        _next_id=max([first_fresh] + [region.id + 1 for region in regions]),
    )


def _inputs(snapshot: CloudSnapshot) -> tuple[NDArray[Any], ...]:
    """What a cell's kinds and its region's statistics read: observations, positions, normals, lambda, weight."""
    return (
        np.ascontiguousarray(snapshot.count),
        np.ascontiguousarray(snapshot.positions),
        np.ascontiguousarray(snapshot.normals),
        np.ascontiguousarray(snapshot.variation),
        np.ascontiguousarray(snapshot.fidelity),
    )


def _bits(snapshot: CloudSnapshot) -> tuple[NDArray[Any], ...]:
    """``_inputs`` as their bit patterns, for ``_fingerprints``."""
    count, positions, normals, variation, fidelity = _inputs(snapshot)
    return (
        count.view(np.uint32), positions.view(np.uint64), normals.view(np.uint32), variation.view(np.uint32),
        fidelity.view(np.uint64),
    )  # fmt: skip


def _label_pieces(
    snapshot: CloudSnapshot,
    subset: IntArray | None,
    inner: NDArray[np.bool_] | None,
    tile_of: NDArray[np.int32],
    tile_keys: IntArray,
    params: _Parameters,
    pieces: dict[int, _Piece],
    tile_pieces: dict[int, tuple[int, ...]],
    piece_of: NDArray[np.int32],
    next_piece: int,
) -> tuple[int, _Columns]:
    """Label the cells of the cubes being relabelled (``subset``: them and the cells within one voxel of them,
    ``inner``: which are theirs; None: every cell) into pieces, added to ``pieces``, ``tile_pieces`` and
    ``piece_of``; returns the next piece id and the new pieces as columns."""
    h = float(snapshot.voxel_size)
    count, positions, normals, variation, fidelity = _inputs(snapshot)
    keys = np.ascontiguousarray(snapshot.keys)
    taken = np.arange(len(keys)) if subset is None else subset
    sub_keys, sub_tile = (keys, tile_of) if subset is None else (keys[subset], tile_of[subset])
    block_of, rank_of, masks, base, near = _layout(sub_keys)
    order, record, flags = _scatter(
        taken, sub_keys, block_of, rank_of, masks, base, positions, count, normals, variation, h, params.threshold
    )
    _sparse_flags(masks, base, near, record, flags, int(params.min_count), BOUNDARY_OFFSET_VOXELS)
    if inner is not None:
        flags[~inner[order]] = 0  # the cells around: their own neighbourhoods are not all here
    added = [_Columns.empty()]
    candidates = np.flatnonzero(flags)
    parents = _components(
        candidates, flags, masks, base, near, np.ascontiguousarray(sub_tile[order]), _runs(numba.get_num_threads())
    )
    for kind, bit in enumerate((_UNCERTAIN, _SPARSE)):
        labels, n_labels = _labels(candidates, flags, parents[kind], bit)
        if n_labels == 0:
            continue
        # by snapshot index: the sums below then add each piece's cells in one order, however it was found
        dense = np.full(len(sub_keys), -1, np.int32)
        dense[order[candidates]] = labels
        chosen = np.flatnonzero(dense >= 0)
        cells = chosen if subset is None else subset[chosen]
        stats, members, offsets = _component_stats(
            dense[chosen], n_labels, cells, positions, normals, fidelity, variation, h
        )
        starts = offsets[:-1]
        member_keys = keys[members]
        min_keys = np.minimum.reduceat(member_keys, starts)
        tiles = tile_keys[tile_of[members[starts]]].tolist()
        ids = np.arange(next_piece, next_piece + n_labels, dtype=np.int32)
        piece_of[kind, members] = np.repeat(ids, np.diff(offsets))
        whole = np.diff(offsets) >= params.min_cells
        regions = iter(_regions(KINDS[kind], stats, members, offsets, member_keys, params.standoff, whole))
        grouped: dict[int, list[int]] = {}
        bounds = offsets.tolist()
        for label, (pid, tile, lowest, alone) in enumerate(
            zip(ids.tolist(), tiles, min_keys.tolist(), whole.tolist(), strict=True)
        ):
            cells_of = members[bounds[label] : bounds[label + 1]]
            pieces[pid] = _Piece(kind, tile, stats[label], cells_of, lowest, next(regions) if alone else None)
            grouped.setdefault(tile, []).append(pid)
        for tile, pids in grouped.items():
            tile_pieces[tile] = tile_pieces.get(tile, ()) + tuple(pids)
        added.append(_Columns(ids.astype(np.int64), stats[:, 4:10].copy(), min_keys, whole))
        next_piece += n_labels
    columns = added[0]
    for more in added[1:]:
        columns = columns.plus(more)
    return next_piece, columns


def _join(
    snapshot: CloudSnapshot,
    pieces: dict[int, _Piece],
    columns: _Columns,
    pairs: NDArray[np.int64],
    params: _Parameters,
    joined_before: dict[frozenset[int], Region],
) -> tuple[list[Region], list[frozenset[int]], IntArray]:
    """The regions (ids -1), the pieces each is made of and its lowest voxel key: pieces of one kind that touch
    across a cube's face (26-neighbourhood; ``pairs`` (E, 2) of ids) are joined, the pairs whose union is least
    wide first, while the union stays within ``max_extent_m`` on every axis (module docstring: "Cubes")."""
    pids, boxes, min_keys = columns.ids, columns.boxes, columns.min_keys
    roots = np.arange(len(pids))
    if len(pids) and len(pairs) and params.tile is not None:
        a, b = np.searchsorted(pids, pairs[:, 0]), np.searchsorted(pids, pairs[:, 1])
        width = np.max(np.maximum(boxes[a, 3:], boxes[b, 3:]) - np.minimum(boxes[a, :3], boxes[b, :3]), axis=1)
        low, high = np.minimum(min_keys[a], min_keys[b]), np.maximum(min_keys[a], min_keys[b])
        ranked = np.lexsort((high, low, width))
        roots = _join_greedily(a[ranked], b[ranked], boxes, float(params.tile))
    order = np.argsort(roots, kind="stable")
    grouped = roots[order]
    starts = np.flatnonzero(np.concatenate([[True], grouped[1:] != grouped[:-1]])) if len(roots) else roots
    sizes = np.diff(np.concatenate([starts, [len(roots)]]))
    found: list[Region] = []
    identities: list[frozenset[int]] = []
    alone = order[starts[sizes == 1]]
    alone = alone[columns.whole[alone]]
    lowest = [min_keys[alone]]
    for pid in pids[alone].tolist():
        found.append(pieces[pid].region)  # type: ignore[arg-type]  # whole: it has one
        identities.append(frozenset((pid,)))
    fresh: list[tuple[frozenset[int], list[int]]] = []
    for start, size in zip(starts[sizes > 1].tolist(), sizes[sizes > 1].tolist(), strict=True):
        members = pids[order[start : start + size]].tolist()
        key = frozenset(members)
        if key in joined_before:
            found.append(joined_before[key])
            identities.append(key)
            lowest.append(min_keys[order[start : start + size]].min(keepdims=True))
        elif sum(len(pieces[p].members) for p in members) >= params.min_cells:
            fresh.append((key, members))
    if fresh:  # the joined regions not seen before: their statistics over all their cells at once
        cells = [np.sort(np.concatenate([pieces[p].members for p in members])) for _, members in fresh]
        labels = np.repeat(np.arange(len(fresh), dtype=np.int32), [len(c) for c in cells])
        _, positions, normals, variation, fidelity = _inputs(snapshot)
        h = float(snapshot.voxel_size)
        stats, members_all, offsets = _component_stats(
            labels, len(fresh), np.concatenate(cells), positions, normals, fidelity, variation, h
        )
        member_keys = snapshot.keys[members_all]
        for kind in range(len(KINDS)):  # the regions of each kind at once, in the order of fresh
            of_kind = np.array([pieces[group[0]].kind == kind for _, group in fresh])
            made = iter(_regions(KINDS[kind], stats, members_all, offsets, member_keys, params.standoff, of_kind))
            for label in np.flatnonzero(of_kind).tolist():
                key, group = fresh[label]
                found.append(next(made))
                identities.append(key)
                lowest.append(np.array([min(pieces[p].min_key for p in group)], np.int64))
    return found, identities, np.concatenate(lowest) if lowest else np.empty(0, np.int64)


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


def _regions(
    kind: str,
    stats: FloatArray,
    members: IntArray,
    offsets: IntArray,
    member_keys: NDArray[np.int64],
    standoff: float,
    chosen: NDArray[np.bool_],
) -> list[Region]:
    """The regions (id -1) of the ``chosen`` (L,) labels of ``_component_stats``' output (stats (L, 16), members
    and their keys (M,), offsets (L + 1,)), in label order. Their arrays are read-only views of arrays made once
    for all of them: made one by one, a region's arrays cost ~10 us, 50 ms for the 5,000 regions of a room."""
    count = stats[:, 3]
    centroids = _readonly(stats[:, 0:3] / count[:, None])
    normals = _readonly(stats[:, 12:15].copy())
    lows, highs = _readonly(stats[:, 4:7].copy()), _readonly(stats[:, 7:10].copy())
    views = _readonly(centroids + standoff * normals)
    areas = stats[:, 10].tolist()
    confidences = (stats[:, 11] / count).tolist()
    cells, keys = _readonly(members), _readonly(member_keys)
    bounds = offsets.tolist()
    out: list[Region] = []
    for label in np.flatnonzero(chosen).tolist():
        area, mean_confidence = areas[label], confidences[label]
        start, stop = bounds[label], bounds[label + 1]
        out.append(
            Region(
                id=-1,
                kind=kind,
                centroid=centroids[label],
                bbox_min=lows[label],
                bbox_max=highs[label],
                cell_count=stop - start,
                area_m2=area,
                mean_confidence=mean_confidence,
                normal=normals[label],
                next_view_position=views[label],
                next_view_target=centroids[label],
                gain=area * (1.0 - mean_confidence) if kind == "uncertain" else area,
                cells=cells[start:stop],
                keys=keys[start:stop],
            )
        )
    return out


def _with_id(region: Region, region_id: int) -> Region:
    """``dataclasses.replace(region, id=region_id)`` without its checks (it costs ~10 us a region)."""
    out = object.__new__(Region)
    out.__dict__.update(region.__dict__)
    object.__setattr__(out, "id", region_id)
    return out


def _assign_ids(
    found: list[Region],
    previous: list[Region],
    overlap: float,
    *,
    kept: dict[int, Region] | None = None,
    fresh: int = 0,
    keys: NDArray[np.int64] | None = None,
) -> list[Region]:
    """Regions in the order of ``found``, with ids carried over from ``previous`` where they overlap enough;
    ``kept``: found index -> the region to give there as it is (the same pieces as before, its id decided);
    fresh ids start above ``fresh`` - 1 and every previous id; keys: the snapshot's cell keys (``_matches``)."""
    kept = kept or {}
    ids: list[int | None] = [None] * len(found)
    for k, region in kept.items():
        ids[k] = region.id
    taken = {region.id for region in kept.values()}
    for kind in KINDS:
        new = [k for k, region in enumerate(found) if region.kind == kind and ids[k] is None]
        old = [k for k, region in enumerate(previous) if region.kind == kind and region.id not in taken]
        if not new or not old:
            continue
        for n_idx, o_idx in _matches([found[k] for k in new], [previous[k] for k in old], overlap, keys):
            ids[new[n_idx]] = previous[old[o_idx]].id
    fresh = max([fresh] + [int(region.id) + 1 for region in previous])
    out: list[Region] = []
    for k, region in enumerate(found):
        if k in kept:
            out.append(kept[k])
            continue
        region_id = ids[k]
        if region_id is None:
            region_id, fresh = fresh, fresh + 1
        out.append(_with_id(region, region_id))
    return out


def _matches(
    new: list[Region], old: list[Region], overlap: float, keys: NDArray[np.int64] | None = None
) -> list[tuple[int, int]]:
    """One-to-one (new, old) pairs sharing >= overlap * min(sizes) voxel keys, greedily by shared keys; keys (N,):
    the snapshot's cell keys, of which the new regions' cells are indices.

    new is in rank order, so ties in shared keys go to the better-ranked new region, then to the earlier old one.
    A key listed by several old regions (they are disjoint when they come from one query) counts for the first.
    """
    old_keys = np.concatenate([np.asarray(region.keys, dtype=np.int64) for region in old])
    old_label = np.repeat(np.arange(len(old), dtype=np.int32), [len(region.keys) for region in old])
    new_offsets = np.zeros(len(new) + 1, np.int64)
    np.cumsum([len(region.keys) for region in new], out=new_offsets[1:])
    old_cells = np.concatenate([np.asarray(region.cells, dtype=np.int64) for region in old])
    # the old regions' cells hold their keys in this snapshot too (an earlier snapshot of its cloud): a cell has
    # one key, so keys are shared where cells are, and an array of the cells finds them without a hash
    dense = (
        keys is not None
        and len(old_cells) == len(old_keys)
        and (len(old_cells) == 0 or 0 <= old_cells.min() <= old_cells.max() < len(keys))
        and np.array_equal(keys[old_cells], old_keys)
    )
    if dense and keys is not None:
        old_ids, new_ids, size = old_cells, np.concatenate([region.cells for region in new]), len(keys)
    else:
        old_ids, new_ids, size = old_keys, np.concatenate([region.keys for region in new]), 0
    n_idx, o_idx, shared = _shared_keys(old_ids, old_label, new_ids, new_offsets, size)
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
    dense: int,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """(new region, old region, shared keys) for every pair sharing a key; new region t has the keys
    new_keys[new_offsets[t]:new_offsets[t + 1]], old_keys (M,) belong to old_label (M,). dense > 0: the keys are
    all in [0, dense) (cell indices), looked up in an array of that size instead of a hash table."""
    capacity = 16
    while capacity < 2 * old_keys.shape[0]:
        capacity *= 2
    mask = np.int64(capacity - 1)
    table_keys = np.full(0 if dense else capacity, _EMPTY, np.int64)
    table_label = np.full(dense if dense else capacity, -1, np.int32)
    for t in range(old_keys.shape[0]):
        key = old_keys[t]
        if dense:
            if table_label[key] < 0:
                table_label[key] = old_label[t]
            continue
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
            if dense:
                label = table_label[key]
            else:
                b = _bucket(key, mask)
                while table_keys[b] != key and table_keys[b] != _EMPTY:
                    b = (b + 1) & mask
                label = table_label[b] if table_keys[b] == key else -1
            if label >= 0:
                hits[n_hits] = label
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


# --- cubes: the grid along which regions are cut, and what changed in them ------------------------------------------


@njit(cache=True, nogil=True)
def _tile_layout(
    keys: NDArray[np.int64],
    edge: int,
    known_tile_of: NDArray[np.int32],
    known_border: NDArray[np.uint8],
    known_tile_keys: NDArray[np.int64],
    known_table: NDArray[np.int64],
) -> tuple[NDArray[np.int32], NDArray[np.int64], NDArray[np.uint8], NDArray[np.int64]]:
    """The cube of edge ``edge`` cells (0: one cube for all) of each cell (N,), numbered by first appearance;
    the cubes' keys (T,) (packed like cell keys); per cell (N,) which faces of its cube it lies on (bit 2a: the
    low face of axis a, bit 2a + 1: the high one); and a table (capacity, 2) of cube key -> number (``_find``).
    known_...: this layout for the first cells (M <= N) of the same keys (empty, and an empty table of 64 rows,
    for none): only the cells after them are placed."""
    n = keys.shape[0]
    start = known_tile_of.shape[0]
    tile_of = np.empty(n, np.int32)
    tile_of[:start] = known_tile_of
    border = np.zeros(n, np.uint8)
    border[:start] = known_border
    table = known_table.copy()
    capacity = table.shape[0]
    n_tiles = known_tile_keys.shape[0]
    tile_keys = np.empty(capacity // 2, np.int64)
    tile_keys[:n_tiles] = known_tile_keys
    last_key, last_index = np.int64(_EMPTY), -1
    for i in range(start, n):
        tk = np.int64(0)
        bits = 0
        if edge > 0:
            for a in range(3):
                v = _coordinate(keys[i], a) - _KEY_OFFSET
                t = v // edge
                local = v - t * edge
                if local == 0:
                    bits |= 1 << (2 * a)
                if local == edge - 1:
                    bits |= 1 << (2 * a + 1)
                tk |= ((t + _KEY_OFFSET) & _KEY_MASK) << np.int64(42 - 21 * a)
        border[i] = bits
        if tk != last_key:  # consecutive cells usually share a cube
            last_index = _find(table, tk)
            if last_index < 0:
                if 2 * (n_tiles + 1) > capacity:
                    capacity *= 2
                    table = np.full((capacity, 2), _EMPTY, np.int64)
                    grown = np.empty(capacity // 2, np.int64)
                    grown[:n_tiles] = tile_keys[:n_tiles]
                    tile_keys = grown
                    for j in range(n_tiles):
                        _put(table, tile_keys[j], j)
                last_index = n_tiles
                _put(table, tk, n_tiles)
                tile_keys[n_tiles] = tk
                n_tiles += 1
            last_key = tk
        tile_of[i] = last_index
    return tile_of, tile_keys[:n_tiles].copy(), border, table


@njit(cache=True, inline="always")
def _put(table: NDArray[np.int64], key: np.int64, value: int) -> None:
    mask = np.int64(table.shape[0] - 1)
    b = _bucket(key, mask)
    while table[b, 0] != _EMPTY:
        b = (b + 1) & mask
    table[b, 0], table[b, 1] = key, value


@njit(cache=True, inline="always")
def _shifted(key: np.int64, ox: int, oy: int, oz: int) -> np.int64:
    """The key of the cube (or cell) ``(ox, oy, oz)`` away from the one of ``key``."""
    return (
        (((_coordinate(key, 0) + ox) & _KEY_MASK) << np.int64(42))
        | (((_coordinate(key, 1) + oy) & _KEY_MASK) << np.int64(21))
        | ((_coordinate(key, 2) + oz) & _KEY_MASK)
    )


@njit(cache=True, inline="always")
def _faces(bits: int, axis: int, offset: int) -> bool:
    """Whether a cell on its cube's faces ``bits`` is within one voxel of the cube ``offset`` (-1, 0, 1) along
    ``axis``."""
    if offset == 0:
        return True
    return bool(bits & (1 << (2 * axis + (offset > 0))))


@njit(cache=True, inline="always")
def _near_cubes(bits: int, tile_key: np.int64, table: NDArray[np.int64], out: NDArray[np.int64]) -> int:
    """The numbers (``table``) of the cubes other than a cell's own within one voxel of it (the cell lies on its
    cube's faces ``bits``, ``_tile_layout``), written to ``out`` (7,); returns how many."""
    m = 0
    for ox in range(-1, 2):
        if not _faces(bits, 0, ox):
            continue
        for oy in range(-1, 2):
            if not _faces(bits, 1, oy):
                continue
            for oz in range(-1, 2):
                if (ox == 0 and oy == 0 and oz == 0) or not _faces(bits, 2, oz):
                    continue
                j = _find(table, _shifted(tile_key, ox, oy, oz))
                if j >= 0:
                    out[m] = j
                    m += 1
    return m


@njit(cache=True, inline="always")
def _mix(h: np.uint64, value: np.uint64) -> np.uint64:
    """splitmix64's finaliser of h ^ value."""
    z = h ^ value
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True, nogil=True)
def _fingerprints(
    count: NDArray[np.uint32],
    positions: NDArray[np.uint64],
    normals: NDArray[np.uint32],
    variation: NDArray[np.uint32],
    fidelity: NDArray[np.uint64],
) -> NDArray[np.uint64]:
    """(N,) a 64-bit hash of the bits of what a cell's kinds and its region's statistics read (``_inputs``): two
    snapshots' cells with equal fingerprints are taken as unchanged. Each step is a bijection of the hash so far,
    so a change of one value always changes it; changes of several collide with odds of about 2^-64. A state keeps
    these (8 bytes a cell) instead of the snapshot (~180)."""
    n = count.shape[0]
    out = np.empty(n, np.uint64)
    prime = np.uint64(0x100000001B3)  # FNV-1a's, over 64-bit words, then one splitmix64 finaliser
    for i in range(n):
        h = (np.uint64(0xCBF29CE484222325) ^ np.uint64(count[i])) * prime
        for a in range(3):
            h = (h ^ positions[i, a]) * prime
            h = (h ^ np.uint64(normals[i, a])) * prime
        h = (h ^ np.uint64(variation[i])) * prime
        out[i] = _mix(h, fidelity[i])
    return out


@njit(cache=True, nogil=True)
def _dirty_tiles(
    before: NDArray[np.uint64],
    now: NDArray[np.uint64],
    tile_of: NDArray[np.int32],
    border: NDArray[np.uint8],
    n_tiles: int,
    tile_keys: NDArray[np.int64],
    table: NDArray[np.int64],
) -> NDArray[np.bool_]:
    """(T,) the cubes to relabel: those holding a cell added since the earlier snapshot (index >= len(before)) or
    changed (its ``_fingerprints`` differ: ``before``, ``now``), and the cubes within one voxel of such a cell (its
    neighbours' kinds read it)."""
    dirty = np.zeros(n_tiles, np.bool_)
    near = np.empty(7, np.int64)
    for i in range(now.shape[0]):
        if i < before.shape[0] and before[i] == now[i]:
            continue
        dirty[tile_of[i]] = True
        if border[i]:
            for t in range(_near_cubes(border[i], tile_keys[tile_of[i]], table, near)):
                dirty[near[t]] = True
    return dirty


@njit(cache=True, nogil=True)
def _subset(
    tile_of: NDArray[np.int32],
    border: NDArray[np.uint8],
    dirty: NDArray[np.bool_],
    tile_keys: NDArray[np.int64],
    table: NDArray[np.int64],
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """The cells to read for relabelling the ``dirty`` cubes, ascending: theirs (inner True) and those of other
    cubes within one voxel of them (inner False: their neighbours' kinds read them)."""
    n = tile_of.shape[0]
    take = np.empty(n, np.int64)
    inner = np.empty(n, np.bool_)
    near = np.empty(7, np.int64)
    m = 0
    for i in range(n):
        t = tile_of[i]
        if dirty[t]:
            take[m], inner[m] = i, True
            m += 1
        elif border[i]:
            for k in range(_near_cubes(border[i], tile_keys[t], table, near)):
                if dirty[near[k]]:
                    take[m], inner[m] = i, False
                    m += 1
                    break
    return take[:m].copy(), inner[:m].copy()


@njit(cache=True, nogil=True)
def _touching_pieces(
    keys: NDArray[np.int64],
    piece_of: NDArray[np.int32],
    tile_of: NDArray[np.int32],
    border: NDArray[np.uint8],
    scan: NDArray[np.int64],
) -> NDArray[np.int64]:
    """(E, 2) the pairs of pieces (ids, lower first, each pair once) of one kind with cells that are
    26-neighbours in different cubes, among the cells ``scan`` (M,)."""
    on_face = np.empty(scan.shape[0], np.int64)
    m = 0
    for t in range(scan.shape[0]):
        i = scan[t]
        if border[i] and (piece_of[0, i] >= 0 or piece_of[1, i] >= 0):
            on_face[m] = i
            m += 1
    capacity = 64
    while capacity < 2 * m:
        capacity *= 2
    cells = np.full((capacity, 2), _EMPTY, np.int64)
    for t in range(m):
        _put(cells, keys[on_face[t]], on_face[t])
    pair_capacity = 64
    pairs = np.full(pair_capacity, _EMPTY, np.int64)
    n_pairs = 0
    for t in range(m):
        i = on_face[t]
        bits = border[i]
        for ox in range(-1, 2):
            for oy in range(-1, 2):
                for oz in range(-1, 2):
                    # a neighbour in another cube: across a face of this cell's cube on one axis at least
                    across = (ox != 0 and _faces(bits, 0, ox)) or (oy != 0 and _faces(bits, 1, oy))
                    if not (across or (oz != 0 and _faces(bits, 2, oz))):
                        continue
                    j = _find(cells, _shifted(keys[i], ox, oy, oz))
                    if j < 0 or tile_of[j] == tile_of[i]:
                        continue
                    for kind in range(2):
                        p, q = piece_of[kind, i], piece_of[kind, j]
                        if p < 0 or q < 0 or p == q:
                            continue
                        key = (np.int64(min(p, q)) << np.int64(31)) | np.int64(max(p, q))
                        if 2 * (n_pairs + 1) > pair_capacity:
                            pair_capacity *= 2
                            grown = np.full(pair_capacity, _EMPTY, np.int64)
                            for b in range(pairs.shape[0]):
                                if pairs[b] != _EMPTY:
                                    _add_key(grown, pairs[b])
                            pairs = grown
                        n_pairs += _add_key(pairs, key)
    out = np.empty((n_pairs, 2), np.int64)
    r = 0
    for b in range(pair_capacity):
        if pairs[b] != _EMPTY:
            out[r, 0], out[r, 1] = pairs[b] >> np.int64(31), pairs[b] & np.int64((1 << 31) - 1)
            r += 1
    return out


@njit(cache=True, inline="always")
def _add_key(table: NDArray[np.int64], key: np.int64) -> int:
    """Put ``key`` in an open-addressing set; 1 if it was not there."""
    mask = np.int64(table.shape[0] - 1)
    b = _bucket(key, mask)
    while table[b] != _EMPTY:
        if table[b] == key:
            return 0
        b = (b + 1) & mask
    table[b] = key
    return 1


@njit(cache=True, nogil=True)
def _join_greedily(
    a: NDArray[np.int64], b: NDArray[np.int64], boxes: NDArray[np.float64], limit: float
) -> NDArray[np.int64]:
    """(P,) a representative of each piece's group: the pairs (a[e], b[e]) are joined in that order when the
    union of the two groups' boxes ((P, 6): min xyz, max xyz) stays within ``limit`` on every axis."""
    parent = np.arange(boxes.shape[0])
    box = boxes.copy()
    for e in range(a.shape[0]):
        ra, rb = _root64(parent, a[e]), _root64(parent, b[e])
        if ra == rb:
            continue
        fits = True
        for axis in range(3):
            if max(box[ra, 3 + axis], box[rb, 3 + axis]) - min(box[ra, axis], box[rb, axis]) > limit:
                fits = False
        if not fits:
            continue
        keep, other = min(ra, rb), max(ra, rb)
        for axis in range(3):
            box[keep, axis] = min(box[keep, axis], box[other, axis])
            box[keep, 3 + axis] = max(box[keep, 3 + axis], box[other, 3 + axis])
        parent[other] = keep
    roots = np.empty(boxes.shape[0], np.int64)
    for p in range(boxes.shape[0]):
        roots[p] = _root64(parent, p)
    return roots


@njit(cache=True, inline="always")
def _root64(parent: NDArray[np.int64], i: int | np.integer[Any]) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return int(i)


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
    taken: NDArray[np.int64],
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
    """The cells ``taken`` (N,) (snapshot indices; ``keys`` (N,) theirs, the rest the snapshot's arrays) in
    compact (Morton block) order: index of each in ``taken`` (N,); (N, 8) position in voxel units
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
        s = taken[i]
        f0 = positions[s, 0] * inverse - (_coordinate(key, 0) - _KEY_OFFSET)
        f1 = positions[s, 1] * inverse - (_coordinate(key, 1) - _KEY_OFFSET)
        f2 = positions[s, 2] * inverse - (_coordinate(key, 2) - _KEY_OFFSET)
        n0, n1, n2 = np.float64(normals[s, 0]), np.float64(normals[s, 1]), np.float64(normals[s, 2])
        area = _section(n0, n1, n2, f0, f1, f2, 0.0, 1.0)[0]
        record[c, 0], record[c, 1], record[c, 2], record[c, 3] = f0, f1, f2, max(area, 0.01)
        record[c, 4], record[c, 5], record[c, 6], record[c, 7] = count[s], n0, n1, n2
        flags[c] = _UNCERTAIN if 1.0 - 3.0 * variation[s] < threshold else 0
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
                if occupied == 1 or seen < min_count * occupied:
                    flags[c] |= _SPARSE
                    c += 1
                    continue
                n0, n1, n2 = np.float64(record[c, 5]), np.float64(record[c, 6]), np.float64(record[c, 7])
                _, g0, g1, g2 = _section(
                    n0, n1, n2, np.float64(record[c, 0]), np.float64(record[c, 1]), np.float64(record[c, 2]), -1.0, 2.0
                )
                o0, o1, o2 = sx / sw - cx - g0, sy / sw - cy - g1, sz / sw - cz - g2
                along = o0 * n0 + o1 * n1 + o2 * n2
                if o0 * o0 + o1 * o1 + o2 * o2 - along * along > limit:
                    flags[c] |= _SPARSE
                c += 1


@njit(cache=True, inline="always")
def _root(parent: NDArray[np.int32], i: int | np.integer[Any]) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return int(i)


@njit(cache=True, nogil=True, parallel=True)
def _components(
    candidates: NDArray[np.int64],
    flags: NDArray[np.uint8],
    masks: NDArray[np.uint64],
    base: NDArray[np.int64],
    near: NDArray[np.int32],
    tiles: NDArray[np.int32],
    runs: int,
) -> NDArray[np.int32]:
    """(2, N) union-find parents of the candidates (compact indices (K,), ascending; the other entries are left
    unset) for the uncertain and the sparse bit, joined over the 26-neighbourhood within a cube (``tiles`` (N,):
    the cube of each compact cell); a root is the lowest cell of its component.

    The blocks are split into ``runs`` runs holding about as many candidates each; a run's pairs are joined in parallel
    with the other runs' (a join links a root to the lower one, so a run's trees stay in its own cells), and the
    pairs that reach another run afterwards, in one thread. Linking to the lower root makes every root the lowest
    cell of its tree whatever the order, so the result does not depend on the number of threads."""
    n = flags.shape[0]
    parent = np.empty((2, n), np.int32)
    for c in candidates:
        parent[0, c] = c
        parent[1, c] = c
    k_all = candidates.shape[0]
    if k_all == 0:
        return parent
    runs = max(1, min(k_all, runs))
    bounds = np.empty(runs + 1, np.int64)  # run q: compact cells [bounds[q], bounds[q + 1]), whole blocks
    bounds[0], bounds[runs] = 0, n
    for q in range(1, runs):
        c = candidates[q * k_all // runs]
        bounds[q] = base[np.searchsorted(base, c, side="right") - 1]
    first = np.searchsorted(candidates, bounds)  # run q's candidates: candidates[first[q]:first[q + 1]]
    across = np.zeros(n, np.uint16)  # per candidate: the forward neighbours (bit m - 14) in another run
    for q in prange(runs):
        lo, hi = bounds[q], bounds[q + 1]
        r, local, k = -1, 0, 0  # block, bit and rank in the block of the last cell reached
        for t in range(first[q], first[q + 1]):
            c = candidates[t]
            if r < 0 or base[r + 1] <= c:
                if r < 0:
                    r = np.searchsorted(base, c, side="right") - 2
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
                if j < 0 or tiles[j] != tiles[c] or not f & flags[j]:
                    continue
                if j < lo or j >= hi:
                    across[c] |= np.uint16(1 << (m - 14))
                    continue
                _union(parent, c, j, f & flags[j])
    for c in candidates:
        if across[c] == 0:
            continue
        r = np.searchsorted(base, c, side="right") - 1
        mask = masks[r]
        local = _nth_bit(mask, c - base[r])
        x, y, z = np.int64(local >> 4), np.int64((local >> 2) & 3), np.int64(local & 3)
        for m in range(14, 27):
            if across[c] & np.uint16(1 << (m - 14)):
                j = _neighbour(r, x + m // 9 - 1, y + (m // 3) % 3 - 1, z + m % 3 - 1, masks, base, near)
                _union(parent, c, j, flags[c] & flags[j])
    return parent


def _runs(threads: int) -> int:
    """``_components``' runs: none to split for one thread, else a few per thread (their sizes vary)."""
    return 1 if threads <= 1 else 4 * threads


@njit(cache=True, inline="always")
def _union(parent: NDArray[np.int32], c: np.int64, j: np.int64, common: np.uint8) -> None:
    """Join c and j in the trees of each bit set in ``common``, the higher root linked to the lower."""
    for bit in range(2):
        if common & (1 << bit):
            a, b = _root(parent[bit], c), _root(parent[bit], j)
            if a != b:
                parent[bit, max(a, b)] = min(a, b)


@njit(cache=True, inline="always")
def _nth_bit(mask: np.uint64, rank: np.int64) -> int:
    """The position of the (rank + 1)-th set bit of mask (rank from 0)."""
    seen = -1
    for local in range(64):
        if (mask >> np.uint64(local)) & _ONE:
            seen += 1
            if seen == rank:
                return local
    return -1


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


@njit(cache=True, nogil=True, parallel=True)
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
    a view along the normal sees, counting a noisy surface spread over several layers of cells once.

    The candidates are grouped by label first (in their order, so each label's sums run over its cells in the
    order given), then each label is summed on its own, in parallel, with a set of squares of its own size
    (one table for all labels would be as large as the candidates and read at random)."""
    offsets = np.zeros(n_labels + 1, np.int64)
    for t in range(labels.shape[0]):
        if labels[t] >= 0:
            offsets[labels[t] + 1] += 1
    for lab in range(n_labels):
        offsets[lab + 1] += offsets[lab]
    members = np.empty(offsets[n_labels], np.int64)
    fill = offsets[:-1].copy()
    for t in range(labels.shape[0]):
        lab = labels[t]
        if lab >= 0:
            members[fill[lab]] = cells[t]
            fill[lab] += 1
    stats = np.zeros((n_labels, 16))
    lanes = min(n_labels, 256)  # labels lane, lane + lanes, ...: big and small labels spread over the threads
    for lane in prange(lanes):
        for lab in range(lane, n_labels, lanes):
            _label_stats(members[offsets[lab] : offsets[lab + 1]], positions, normals, fidelity, variation,
                         voxel_size, stats[lab])  # fmt: skip
    return stats, members, offsets


@njit(cache=True, nogil=True)
def _label_stats(
    members: NDArray[np.int64],
    positions: NDArray[np.float64],
    normals: NDArray[np.float32],
    fidelity: NDArray[np.float64],
    variation: NDArray[np.float32],
    voxel_size: float,
    row: NDArray[np.float64],
) -> None:
    """``_component_stats``' row (16,) of one label, its members (M,) sorted ascending in place."""
    sorted_already = True
    for k in range(1, members.shape[0]):
        if members[k] < members[k - 1]:
            sorted_already = False
            break
    plain = np.zeros(3)
    row[4:7] = np.inf
    row[7:10] = -np.inf
    for k in range(members.shape[0]):
        i = members[k]
        w = fidelity[i]
        for a in range(3):
            p = positions[i, a]
            row[a] += p
            row[4 + a] = min(row[4 + a], p)
            row[7 + a] = max(row[7 + a], p)
            row[12 + a] += w * normals[i, a]
            plain[a] += normals[i, a]
        row[3] += 1.0
        row[11] += 1.0 - 3.0 * variation[i]
        row[15] += w
    n0, n1, n2 = row[12], row[13], row[14]
    norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if not norm > 1e-9 * row[15]:
        n0, n1, n2 = plain[0], plain[1], plain[2]
        norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if not norm > 1e-6 * row[3]:
            n0, n1, n2, norm = 0.0, 0.0, 1.0, 1.0
    n0, n1, n2 = n0 / norm, n1 / norm, n2 / norm
    row[12], row[13], row[14] = n0, n1, n2
    # tangent basis: t1 = n x (the axis least along n), t2 = n x t1
    if abs(n0) <= abs(n1) and abs(n0) <= abs(n2):
        t0, t1, t2 = 0.0, n2, -n1
    elif abs(n1) <= abs(n2):
        t0, t1, t2 = -n2, 0.0, n0
    else:
        t0, t1, t2 = n1, -n0, 0.0
    tn = np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    t0, t1, t2 = t0 / tn, t1 / tn, t2 / tn
    s0, s1, s2 = n1 * t2 - n2 * t1, n2 * t0 - n0 * t2, n0 * t1 - n1 * t0
    capacity = 16
    while capacity < 2 * members.shape[0]:
        capacity *= 2
    mask = np.int64(capacity - 1)
    seen = np.full(capacity, _EMPTY, np.int64)
    inverse = 1.0 / voxel_size
    count = row[3]
    m0, m1, m2 = row[0] / count, row[1] / count, row[2] / count
    for k in range(members.shape[0]):
        i = members[k]
        q0, q1, q2 = positions[i, 0] - m0, positions[i, 1] - m1, positions[i, 2] - m2
        u = ((0.0 + q0 * t0) + q1 * t1) + q2 * t2
        v = ((0.0 + q0 * s0) + q1 * s1) + q2 * s2
        iu = np.int64(np.floor(u * inverse)) + _KEY_OFFSET
        iv = np.int64(np.floor(v * inverse)) + _KEY_OFFSET
        key = ((iu & _KEY_MASK) << 21) | (iv & _KEY_MASK)
        b = _bucket(key, mask)
        while seen[b] != key and seen[b] != _EMPTY:
            b = (b + 1) & mask
        if seen[b] == _EMPTY:
            seen[b] = key
            row[10] += voxel_size * voxel_size
    if not sorted_already:
        members.sort()
