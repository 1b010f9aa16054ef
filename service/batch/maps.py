"""``scanfuse batch maps``: the fits and map volumes of a batch store, tile by tile (see :mod:`service.batch`)."""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion.cell_tables import Tile, neighbour_tiles
from service.batch.executors import Progress, completed, failure_cleanup
from service.batch.store import FORMAT, MAPS, BatchError, publish, read_index
from service.batch.tasks import CLOUD_SCALE, map_halo_cells, map_tile


@dataclass(frozen=True)
class MapsResult:
    out: Path
    tiles: int
    cells: int
    samples: int
    seconds: float


def batch_maps(out: Path, *, executor: Any, stride: int = 2, progress: Progress | None = None) -> MapsResult:
    """Fits and map volumes of a store written by :func:`batch_merge`, tile by tile, into ``out/maps.zarr``
    (replaced). ``stride``: the volumes sample the centre of every stride-th cell along each axis."""
    start = time.perf_counter()
    index = read_index(out)
    edge = int(index["tile_cells"])
    if int(stride) != stride or stride < 1 or edge % stride:
        raise BatchError(f"--stride must be a positive divisor of the tile size ({edge} cells), got {stride}")
    if map_halo_cells(CLOUD_SCALE) >= edge:
        raise BatchError(f"tiles of {edge} cells are narrower than the maps' halo; merge with larger tiles")
    occupied = frozenset(tuple(item["tile"]) for item in index["tiles"])
    # maps reach a few cells past the cells: the tiles next to occupied ones get their chunk too
    volume_tiles = sorted({t for tile in occupied for t in neighbour_tiles(tile)})
    maps_meta, shape = _layout(volume_tiles, edge=edge, stride=int(stride), voxel=float(index["voxel_size"]))
    index = {**index, "maps": maps_meta}
    target = out / MAPS
    staging = out / f".{MAPS}.partial"  # the previous maps stay until these are whole
    _create_volumes(staging, maps_meta, shape=shape, side=edge // int(stride))
    report = progress or (lambda stage, done, total: None)
    futures = [
        executor.submit(map_tile, str(out), tile, str(staging), index=index, occupied=occupied) for tile in volume_tiles
    ]
    results = []
    report("maps", 0, len(futures))
    with failure_cleanup(executor, futures, staging):
        for done, future in enumerate(completed(executor, futures), start=1):
            results.append(future.result())
            report("maps", done, len(futures))
    summary = {
        **maps_meta,
        "tiles": len(volume_tiles),
        "cells": sum(item["cells"] for item in results),
        "samples": len(volume_tiles) * (edge // int(stride)) ** 3,
        "shape": shape,
    }
    (staging / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    publish(staging, target)
    return MapsResult(
        out=target,
        tiles=len(volume_tiles),
        cells=summary["cells"],
        samples=summary["samples"],
        seconds=time.perf_counter() - start,
    )


def _layout(volume_tiles: list[Tile], *, edge: int, stride: int, voxel: float) -> tuple[dict[str, Any], list[int]]:
    """The volumes' metadata (stride, first tile, sample step and origin in metres) and their shape (3,)."""
    tiles_array = np.asarray(volume_tiles, np.int64).reshape(-1, 3)
    origin = tiles_array.min(axis=0) if len(tiles_array) else np.zeros(3, np.int64)
    span = (tiles_array.max(axis=0) - origin + 1) if len(tiles_array) else np.zeros(3, np.int64)
    maps_meta: dict[str, Any] = {
        "stride": stride,
        "origin_tile": [int(v) for v in origin],
        "step_m": voxel * stride,
        "origin_m": [float(v) for v in (origin * edge + 0.5) * voxel],
        "scale": CLOUD_SCALE,
    }
    return maps_meta, [int(v) * (edge // stride) for v in span]


def _create_volumes(staging: Path, maps_meta: dict[str, Any], *, shape: list[int], side: int) -> None:
    """An empty maps.zarr at ``staging``: the F_P and C_P volumes (chunks of one tile each) and the fits group."""
    import zarr

    shutil.rmtree(staging, ignore_errors=True)
    store: Any = zarr.open_group(str(staging), mode="w")
    store.attrs.update({"format": FORMAT, **maps_meta})
    for name, meaning in (("likelihood", "F_P of Eq. 5"), ("confidence_map", "C_P of Eq. 6, larger = less sure")):
        array = store.create_array(name, shape=tuple(shape), chunks=(side, side, side), dtype="f4", fill_value=0.0)
        array.attrs.update({"meaning": meaning, "axes": ["x", "y", "z"], **maps_meta})
    store.require_group("fits")
