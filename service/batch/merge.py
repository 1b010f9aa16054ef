"""``scanfuse batch merge``: scans merged into a tiled cell store, a map-reduce over scans and tiles (see
:mod:`service.batch`)."""

from __future__ import annotations

import json
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusion.cell_tables import Tile
from ingest.recording import is_recording
from service.batch.executors import Progress, completed, failure_cleanup, settled
from service.batch.store import CELLS, FORMAT, INDEX, BatchError, publish, staging_folder, write_tile
from service.batch.tasks import CLOUD_SCALE, pick_tile, reduce_tables, scan_partial, tiles_in

FAN_IN = 8


@dataclass(frozen=True)
class MergeResult:
    out: Path
    scans: int
    tiles: int
    cells: int
    observations: int
    seconds: float


def batch_merge(
    sources: Sequence[Path],
    out: Path,
    *,
    executor: Any,
    voxel_size: float,
    fidelity: bool = True,
    sigma_mm: float | None = None,
    tile_cells: int = 64,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> MergeResult:
    """Merge scans into a tiled cell store at ``out`` (see :mod:`service.batch`); equal to ``scanfuse merge`` of
    ``sources`` in that order. Nothing is left at ``out`` when a scan fails; an existing store is replaced only
    with ``overwrite``."""
    start = time.perf_counter()
    _check_inputs(sources, voxel_size=voxel_size, tile_cells=tile_cells)
    import zarr

    staging = staging_folder(out, overwrite=overwrite)
    zarr.open_group(str(staging / CELLS), mode="w")  # the root, before workers add their tiles to it
    report = progress or (lambda stage, done, total: None)
    options = {"voxel_size": voxel_size, "fidelity": fidelity, "sigma_mm": sigma_mm, "tile_cells": int(tile_cells)}
    writes: list[Any] = []  # cancelled if the job fails, so no task writes into the removed staging folder
    with failure_cleanup(executor, writes, staging):
        per_tile = _reduce_scans(executor, sources, options, report)
        for tile in sorted(per_tile):
            tables = per_tile.pop(tile)
            while len(tables) > 1:
                tables = [
                    executor.submit(reduce_tables, *tables[i : i + FAN_IN]) for i in range(0, len(tables), FAN_IN)
                ]
            writes.append(executor.submit(write_tile, str(staging), tile, tables[0]))
        tiles: list[dict[str, Any]] = []
        report("tiles", 0, len(writes))
        for done, write in enumerate(completed(executor, writes), start=1):
            tile, cells, observations = write.result()
            tiles.append({"tile": list(tile), "cells": cells, "observations": observations})
            report("tiles", done, len(writes))
        index = _index(sources, sorted(tiles, key=lambda item: item["tile"]), options)
        (staging / INDEX).write_text(json.dumps(index, indent=1) + "\n")
        publish(staging, out)
    return MergeResult(
        out=out,
        scans=len(sources),
        tiles=len(tiles),
        cells=index["cells"],
        observations=index["observations"],
        seconds=time.perf_counter() - start,
    )


def _check_inputs(sources: Sequence[Path], *, voxel_size: float, tile_cells: int) -> None:
    if not sources:
        raise BatchError("batch merge needs at least one scan")
    missing = [str(path) for path in sources if not path.exists()]
    if missing:
        raise BatchError(f"no such scan: {', '.join(missing[:5])}" + (" ..." if len(missing) > 5 else ""))
    if not voxel_size > 0:
        raise BatchError(f"the voxel size must be positive, got {voxel_size}")
    if int(tile_cells) != tile_cells or tile_cells < 8:
        raise BatchError(f"tiles must be at least 8 cells across, got {tile_cells}")


def _reduce_scans(
    executor: Any, sources: Sequence[Path], options: dict[str, Any], report: Progress
) -> dict[Tile, list[Any]]:
    """Each scan's partial table, picked apart by tile as the scans finish and reduced FAN_IN at a time: per
    tile, the futures of the tables still to merge (at most FAN_IN - 1 of them)."""
    listings, scans = [], {}  # a scan's future is dropped once its tiles are picked
    for order, path in enumerate(sources):
        partial = executor.submit(scan_partial, str(path.resolve()), order, **options)
        listings.append(executor.submit(tiles_in, partial))
        scans[id(listings[-1])] = partial
    per_tile: dict[Tile, list[Any]] = {}
    report("scans", 0, len(sources))
    for done, listing in enumerate(completed(executor, listings), start=1):
        partial = scans.pop(id(listing))
        for tile in listing.result():
            pending = per_tile.setdefault(tuple(tile), [])
            pending.append(settled(executor, executor.submit(pick_tile, partial, tile)))
            if len(pending) == FAN_IN:  # reduce while scans come in: no tile waits with more tables than this
                pending[:] = [settled(executor, executor.submit(reduce_tables, *pending))]
        del partial  # Dask frees the scan's cells once its picks ran
        report("scans", done, len(sources))
    return per_tile


def _index(sources: Sequence[Path], tiles: list[dict[str, Any]], options: dict[str, Any]) -> dict[str, Any]:
    """The store's index.json: its format and id, the merge's parameters and inputs, the tiles' counts."""
    return {
        "format": FORMAT,
        "id": uuid.uuid4().hex,
        "voxel_size": options["voxel_size"],
        "tile_cells": options["tile_cells"],
        "fidelity": options["fidelity"],
        "scale": CLOUD_SCALE,
        "inputs": [str(path) for path in sources],
        "cells": sum(item["cells"] for item in tiles),
        "observations": sum(item["observations"] for item in tiles),
        "tiles": tiles,
    }


def iter_sources(paths: Iterable[Path]) -> list[Path]:
    """The scans named on the command line, in order; a folder of recordings stands for its recordings."""
    scans: list[Path] = []
    for path in paths:
        if path.is_dir() and not is_recording(path) and _holds_recordings(path):
            scans.extend(sorted(p for p in path.iterdir() if is_recording(p) or p.suffix == ".ply"))
        else:
            scans.append(path)
    return scans


def _holds_recordings(folder: Path) -> bool:
    return any(is_recording(p) for p in folder.iterdir() if p.is_dir())
