"""Cell tables: the fused cloud's sufficient statistics as plain arrays, to merge and split anywhere.

A cell keeps sums over its observations (count, W = sum w, sum w^2, S1 = sum w p, M2 = sum w (p - c)(p - c)^T
about its centre c, sum w Omega; see
:mod:`fusion.fused_cloud`), so two tables over the same voxel grid merge by adding the rows with equal keys:
merging is associative and commutative, and the order only changes floating-point rounding. This is what
lets a large archive be fused on many machines (``scanfuse batch``): each recording becomes a partial table,
tables are split by spatial tile and reduced tile by tile, and C_i, normals and lambda_i (Eqs. 3, 8; Sec.
3.2) of a tile's cells are computed from the tile plus a halo of its neighbours' cells as wide as the
kernel's reach (``fusion.fused_cloud.statistics_reach``).

The one quantity that is not a sum is a normal's side: a new cell's normal starts facing the viewpoint of
its first observation. A table keeps that orientation hint per cell with the rank (``order``) of the table
it came from; a merge keeps the hint of the lowest rank, the one a single machine fusing the tables in rank
order would have kept.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from fusion import _cells
from fusion._validation import as_non_negative_int, as_positive_int

FloatArray = NDArray[np.float64]
Tile = tuple[int, int, int]


@dataclass(frozen=True, eq=False)
class CellTable:
    """Sufficient statistics of N fused cells, sorted by key (arrays of N rows).

    keys (N,) int64: packed voxel coordinates. count (N,) int32: observations. w (N,): sum of fidelity
    weights. w2 (N,): sum of squared weights. s1 (N, 3): sum w p. m2 (N, 6): sum w (p - c)(p - c)^T about the
    cell's centre c. omega (N, 6): sum w Omega. Both in unique entries xx xy xz yy yz zz. last_frame (N,)
    int32: last frame index that touched the cell. hint (N, 3) float32: the orientation hint of the normal.
    order (N,) int32: rank of the table the hint came from.
    voxel_size: cell edge in metres (tables merge only on the same grid).
    """

    keys: NDArray[np.int64]
    count: NDArray[np.int32]
    w: FloatArray
    w2: FloatArray
    s1: FloatArray
    m2: FloatArray
    omega: FloatArray
    last_frame: NDArray[np.int32]
    hint: NDArray[np.float32]
    order: NDArray[np.int32]
    voxel_size: float

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def nbytes(self) -> int:
        return int(sum(getattr(self, f.name).nbytes for f in fields(self) if f.name != "voxel_size"))

    @property
    def voxels(self) -> NDArray[np.int64]:
        """(N, 3) integer voxel coordinates."""
        return np.asarray(_cells.unpack(self.keys))

    def take(self, index: NDArray[np.intp] | NDArray[np.bool_]) -> CellTable:
        """The rows ``index`` (integer indices in increasing order, or a boolean mask)."""
        values = {f.name: getattr(self, f.name)[index] for f in fields(self) if f.name != "voxel_size"}
        return CellTable(**values, voxel_size=self.voxel_size)

    def arrays(self) -> dict[str, NDArray[np.generic]]:
        """The table's arrays by field name (for writing to disk)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "voxel_size"}


def empty_table(voxel_size: float) -> CellTable:
    return CellTable(
        keys=np.zeros(0, np.int64),
        count=np.zeros(0, np.int32),
        w=np.zeros(0),
        w2=np.zeros(0),
        s1=np.zeros((0, 3)),
        m2=np.zeros((0, 6)),
        omega=np.zeros((0, 6)),
        last_frame=np.zeros(0, np.int32),
        hint=np.zeros((0, 3), np.float32),
        order=np.zeros(0, np.int32),
        voxel_size=float(voxel_size),
    )


def table_from_arrays(arrays: dict[str, NDArray[np.generic]], *, voxel_size: float) -> CellTable:
    """A table from the arrays of :meth:`CellTable.arrays` (e.g. read back from disk), validated."""
    names = [f.name for f in fields(CellTable) if f.name != "voxel_size"]
    missing = [name for name in names if name not in arrays]
    if missing == ["m2"]:
        raise ValueError(
            "cell table lacks the second moments (m2): it was written by a scanfuse before 2026-12 whose cells kept "
            "no scatter; merge its scans again"
        )
    if missing:
        raise ValueError(f"cell table lacks the arrays {missing}")
    n = len(arrays["keys"])
    widths = {"s1": 3, "m2": 6, "omega": 6, "hint": 3}
    for name in names:
        shape = (n, widths[name]) if name in widths else (n,)
        if np.shape(arrays[name]) != shape:
            raise ValueError(f"cell table array {name!r} has shape {np.shape(arrays[name])}, expected {shape}")
    keys = np.asarray(arrays["keys"], np.int64)
    if n > 1 and not np.all(keys[1:] > keys[:-1]):
        raise ValueError("cell table keys are not sorted and unique")
    w = np.asarray(arrays["w"], np.float64)
    if not (np.isfinite(w).all() and (w > 0).all()):
        raise ValueError("cell table weights must be finite and positive")
    return CellTable(
        keys=keys,
        count=np.asarray(arrays["count"], np.int32),
        w=w,
        w2=np.asarray(arrays["w2"], np.float64),
        s1=np.asarray(arrays["s1"], np.float64),
        m2=np.asarray(arrays["m2"], np.float64),
        omega=np.asarray(arrays["omega"], np.float64),
        last_frame=np.asarray(arrays["last_frame"], np.int32),
        hint=np.asarray(arrays["hint"], np.float32),
        order=np.asarray(arrays["order"], np.int32),
        voxel_size=float(voxel_size),
    )


def merge_tables(tables: Sequence[CellTable]) -> CellTable:
    """One table holding the sums of all ``tables`` (same voxel size): rows with equal keys are added,
    last_frame is their maximum, and the orientation hint is that of the lowest ``order``."""
    if not tables:
        raise ValueError("merge_tables needs at least one table")
    voxel = tables[0].voxel_size
    for table in tables[1:]:
        if not np.isclose(table.voxel_size, voxel, rtol=1e-12, atol=0.0):
            raise ValueError(f"cannot merge cell tables of voxel sizes {voxel} and {table.voxel_size}")
    tables = [table for table in tables if len(table)]
    if not tables:
        return empty_table(voxel)
    if len(tables) == 1:
        return tables[0]
    keys = np.concatenate([t.keys for t in tables])
    order = np.concatenate([t.order for t in tables])
    rows = np.lexsort((order, keys))  # by key, then by order: each key's first row holds the kept hint
    keys, order = keys[rows], order[rows]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])

    def summed(name: str) -> FloatArray:
        return np.add.reduceat(np.concatenate([getattr(t, name) for t in tables])[rows], starts, axis=0)

    last = np.maximum.reduceat(np.concatenate([t.last_frame for t in tables])[rows], starts)
    return CellTable(
        keys=keys[starts],
        count=summed("count").astype(np.int32),
        w=summed("w"),
        w2=summed("w2"),
        s1=summed("s1"),
        m2=summed("m2"),
        omega=summed("omega"),
        last_frame=last.astype(np.int32),
        hint=np.concatenate([t.hint for t in tables])[rows][starts],
        order=order[starts],
        voxel_size=voxel,
    )


def tiles_of(table: CellTable, *, tile_cells: int) -> NDArray[np.int64]:
    """(N, 3) tile coordinates of the cells: voxel coordinates floor-divided by ``tile_cells``."""
    return np.floor_divide(table.voxels, as_positive_int(tile_cells, name="tile_cells"))


def split_by_tile(table: CellTable, *, tile_cells: int) -> dict[Tile, CellTable]:
    """The table cut into cubes of ``tile_cells`` cells per edge, keyed by tile coordinates."""
    if len(table) == 0:
        return {}
    tiles = tiles_of(table, tile_cells=tile_cells)
    unique, inverse = np.unique(tiles, axis=0, return_inverse=True)
    rows = np.argsort(inverse.reshape(-1), kind="stable")  # keeps the key order inside each tile
    bounds = np.searchsorted(inverse.reshape(-1)[rows], np.arange(len(unique) + 1))
    return {
        (int(t[0]), int(t[1]), int(t[2])): table.take(rows[bounds[i] : bounds[i + 1]]) for i, t in enumerate(unique)
    }


def tile_box(tile: Tile, *, tile_cells: int, halo: int = 0) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(lower, upper) voxel coordinates, inclusive, of a tile grown by ``halo`` cells on every side."""
    edge = as_positive_int(tile_cells, name="tile_cells")
    halo = as_non_negative_int(halo, name="halo")
    lower = np.asarray(tile, np.int64) * edge - halo
    return lower, lower + edge - 1 + 2 * halo


def select_box(table: CellTable, lower: NDArray[np.int64], upper: NDArray[np.int64]) -> CellTable:
    """The cells whose voxel coordinates lie in the inclusive box [lower, upper]."""
    if len(table) == 0:
        return table
    voxels = table.voxels
    return table.take(np.all((voxels >= lower) & (voxels <= upper), axis=1))


def neighbour_tiles(tile: Tile, *, reach: int = 1) -> list[Tile]:
    """The tiles within ``reach`` tiles of ``tile`` along every axis, itself included."""
    span = range(-reach, reach + 1)
    return [(tile[0] + dx, tile[1] + dy, tile[2] + dz) for dx in span for dy in span for dz in span]
