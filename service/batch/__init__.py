"""scanfuse batch: fuse scan archives and compute their maps tile by tile, on Dask or in this process.

The fused cloud's cells hold sums (see :mod:`fusion.cell_tables`), so an archive fuses like a map-reduce:

merge:  each scan (recording, dataset folder or PLY) -> on a worker: the scan fused on its own, its per-point
        confidence (Sec. 6.2) -> a partial cell table of the merged cloud, split by spatial tile
        -> per tile, a tree of merges (fan-in 8) -> the tile's table written to ``DIR/cells.zarr/<tile>``.
        No task holds more than one scan's cells or one tile's; the result equals ``scanfuse merge``.
maps:   per tile of the merged cloud and each tile next to one: the tile's cells plus a halo of its neighbours'
        cells wide enough for the Gaussian support -> C_i, normals, lambda_i (Eqs. 3, 8) of the tile's cells
        (``DIR/maps.zarr/fits/<tile>``) and F_P, C_P (Eqs. 5, 6) on the tile's samples (one chunk of the
        volumes ``DIR/maps.zarr/likelihood`` and ``confidence_map``). Equal to one machine's run.

Tasks are plain functions of paths and arrays. With a Dask client they run on its workers (every worker reads
the inputs and writes ``DIR``: on a cluster, both must be on a shared file system); with :class:`InProcess`
they run here, one after the other. Dask recomputes the tasks of a lost worker from their inputs; writes are
idempotent, so a retried tile overwrites what a lost attempt may have left.
"""

from service.batch.executors import TASK_THREADS, InProcess, completed, open_executor
from service.batch.maps import MapsResult, batch_maps
from service.batch.merge import FAN_IN, MergeResult, batch_merge, iter_sources
from service.batch.store import (
    CELLS,
    FORMAT,
    INDEX,
    MAPS,
    BatchError,
    read_cells,
    read_fits,
    read_index,
    read_tile,
    tile_name,
)
from service.batch.tasks import CLOUD_SCALE, map_halo_cells, map_tile, scan_partial, tile_samples

__all__ = [
    "CELLS",
    "CLOUD_SCALE",
    "FAN_IN",
    "FORMAT",
    "INDEX",
    "MAPS",
    "TASK_THREADS",
    "BatchError",
    "InProcess",
    "MapsResult",
    "MergeResult",
    "batch_maps",
    "batch_merge",
    "completed",
    "iter_sources",
    "map_halo_cells",
    "map_tile",
    "open_executor",
    "read_cells",
    "read_fits",
    "read_index",
    "read_tile",
    "scan_partial",
    "tile_name",
    "tile_samples",
]
