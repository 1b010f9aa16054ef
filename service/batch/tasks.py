"""scanfuse batch's tasks: module-level functions of paths and plain values, run on Dask's workers or here."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion import FusedCloud, cloud_maps
from fusion.cell_tables import CellTable, Tile, merge_tables, neighbour_tiles, select_box, split_by_tile, tile_box
from fusion.fused_cloud import DEFAULT_KERNEL_VOXELS, statistics_reach
from fusion.local_fits import DEFAULT_CUTOFF
from fusion.reconstruction import integrate_scan
from service.applications import load_scan
from service.batch.executors import limit_threads
from service.batch.store import MAPS, BatchError, read_tile, tile_name

# the fused cloud's kernel: sigma = scale * voxel (FusedCloud's default, which scanfuse merge uses)
CLOUD_SCALE = DEFAULT_KERNEL_VOXELS


def scan_partial(
    source: str, order: int, *, voxel_size: float, fidelity: bool, sigma_mm: float | None, tile_cells: int
) -> dict[Tile, CellTable]:
    """One scan's contribution to the merged cloud, split by tile: its cells as ``scanfuse merge`` integrates
    them as scan number ``order`` (confidence-weighted, Sec. 6.2)."""
    from ingest import IngestError

    limit_threads()
    try:
        points, covariances = load_scan(Path(source), voxel=voxel_size, sigma_mm=sigma_mm)
        cloud = FusedCloud(voxel_size, fidelity=fidelity)
        if len(points):
            integrate_scan(cloud, points, covariances)
    except (IngestError, ValueError, OSError) as exc:
        raise BatchError(f"{source}: {exc}") from None
    return split_by_tile(cloud.cell_table(order=order, frame_offset=order), tile_cells=tile_cells)


def tiles_in(partial: dict[Tile, CellTable]) -> list[Tile]:
    return sorted(partial)


def pick_tile(partial: dict[Tile, CellTable], tile: Tile) -> CellTable:
    return partial[tile]


def reduce_tables(*tables: CellTable) -> CellTable:
    return merge_tables(tables)


def map_tile(
    out: str, tile: Tile, maps: str | None = None, *, index: dict[str, Any], occupied: frozenset[Tile]
) -> dict[str, Any]:
    """Fits of one tile's cells and its chunk of the map volumes (written into the Zarr group ``maps``, by
    default the store's maps.zarr), from the tile and its halo of the store ``out`` (see :mod:`service.batch`)."""
    import zarr

    limit_threads()
    start = time.perf_counter()
    voxel, edge, stride = float(index["voxel_size"]), int(index["tile_cells"]), int(index["maps"]["stride"])
    halo = map_halo_cells(CLOUD_SCALE)
    store_id = str(index.get("id", ""))
    tables = [read_tile(out, t, voxel_size=voxel, store_id=store_id) for t in neighbour_tiles(tile) if t in occupied]
    lower, upper = tile_box(tile, tile_cells=edge, halo=halo)
    parts = [select_box(table, lower, upper) for table in tables if table is not None]
    cells = merge_tables(parts) if parts else None
    store: Any = zarr.open_group(maps if maps is not None else str(Path(out) / MAPS), mode="a")
    own = 0
    likelihood: NDArray[np.float32] = np.zeros(0, np.float32)
    confidence = likelihood
    if cells is not None and len(cells):
        snapshot = FusedCloud.from_table(cells, kernel_sigma_m=CLOUD_SCALE * voxel).snapshot()
        inner_lower, inner_upper = tile_box(tile, tile_cells=edge)
        voxels = snapshot.voxels
        mine = np.flatnonzero(np.all((voxels >= inner_lower) & (voxels <= inner_upper), axis=1))
        own = len(mine)
        if own:
            fits = store.require_group("fits").require_group(tile_name(tile))
            for name, values in _fit_arrays(snapshot, mine).items():
                fits.create_array(name, data=values, overwrite=True)
        samples = tile_samples(tile, tile_cells=edge, stride=stride, voxel_size=voxel)
        f_p, c_p = cloud_maps(snapshot, samples)
        side = edge // stride
        likelihood = f_p.astype(np.float32).reshape(side, side, side)
        confidence = c_p.astype(np.float32).reshape(side, side, side)
        origin = np.asarray(index["maps"]["origin_tile"], np.int64)
        at = [slice(int(t - o) * side, int(t - o + 1) * side) for t, o in zip(tile, origin, strict=True)]
        store["likelihood"][tuple(at)] = likelihood
        store["confidence_map"][tuple(at)] = confidence
    return {
        "tile": list(tile),
        "cells": own,
        "halo_cells": 0 if cells is None else len(cells) - own,
        "max_likelihood": float(likelihood.max(initial=0.0)),
        "seconds": round(time.perf_counter() - start, 4),
    }


def _fit_arrays(snapshot: Any, rows: NDArray[np.intp]) -> dict[str, NDArray[Any]]:
    return {
        "keys": snapshot.keys[rows],
        "positions": snapshot.positions[rows],
        "normals": snapshot.normals[rows],
        "variation": snapshot.variation[rows],
        "confidence": snapshot.confidence[rows],
        "fidelity": snapshot.fidelity[rows],
        "count": snapshot.count[rows],
        "covariance6": snapshot.covariance6[rows],
        "local_covariance6": snapshot.local_covariance6[rows],
    }


def map_halo_cells(scale: float) -> int:
    """Cells around a tile whose fits the tile's maps need: the kernels reach DEFAULT_CUTOFF * scale cells from
    a cell's mean (anywhere inside its cell, one ring more), plus the rings those cells' own statistics reach
    (Eq. 3 over the cells within the kernel's cutoff)."""
    return int(np.ceil(DEFAULT_CUTOFF * scale)) + 1 + statistics_reach(scale, voxel_size=1.0, cutoff=DEFAULT_CUTOFF)


def tile_samples(tile: Tile, *, tile_cells: int, stride: int, voxel_size: float) -> NDArray[np.float64]:
    """(S^3, 3) map samples of a tile, S = tile_cells / stride: the centres of every stride-th cell, x fastest
    last (C order of the volume's (x, y, z) axes)."""
    lower, _ = tile_box(tile, tile_cells=tile_cells)
    axis = np.arange(0, tile_cells, stride)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return np.asarray((lower + grid + 0.5) * voxel_size, dtype=np.float64)
