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

from __future__ import annotations

import functools
import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion import FusedCloud, cloud_maps
from fusion.cell_tables import (
    CellTable,
    Tile,
    empty_table,
    merge_tables,
    neighbour_tiles,
    select_box,
    split_by_tile,
    table_from_arrays,
    tile_box,
)
from fusion.local_fits import DEFAULT_CUTOFF
from fusion.reconstruction import integrate_scan
from ingest.recording import is_recording
from service.applications import load_scan

FORMAT = "scanfuse-batch/1"
INDEX = "index.json"
CELLS = "cells.zarr"
MAPS = "maps.zarr"
FAN_IN = 8
# the fused cloud's kernel: sigma = scale * voxel (FusedCloud's default, which scanfuse merge uses)
CLOUD_SCALE = 0.75

Progress = Callable[[str, int, int], None]  # (stage, done, total)


class BatchError(ValueError):
    """A batch job that cannot run or failed: the message names the input or the output."""


# --- executors: Dask's client, or the same calls in this process ------------------------------------------------


class Deferred:
    """A task of :class:`InProcess`: run when its result is first asked for (then its inputs are let go)."""

    def __init__(self, function: Callable[..., Any], args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        self._call: tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]] | None = (function, args, kwargs)
        self._value: Any = None

    def result(self) -> Any:
        if self._call is not None:
            function, args, kwargs = self._call
            self._value = function(*(_resolved(a) for a in args), **{k: _resolved(v) for k, v in kwargs.items()})
            self._call = None
        return self._value


def _resolved(item: Any) -> Any:
    return item.result() if isinstance(item, Deferred) else item


class InProcess:
    """Runs the tasks in this process, each when its result is needed: the graph of a Dask run, without a
    cluster. Meant for small inputs: every scan's partial table stays in memory until its tiles are merged."""

    dashboard_link: str | None = None

    def submit(self, function: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Deferred:
        return Deferred(function, args, kwargs)


def _settled(executor: Any, future: Any) -> Any:
    """In process, run the task now (so the scan it reads can be let go); on Dask, leave it to the scheduler."""
    if isinstance(executor, InProcess):
        future.result()
    return future


def completed(executor: Any, futures: Sequence[Any]) -> Iterator[Any]:
    """The futures in the order they finish (Dask), or in order (in process)."""
    if isinstance(executor, InProcess):
        yield from futures
        return
    from distributed import as_completed

    yield from as_completed(list(futures))  # type: ignore[no-untyped-call]


@contextmanager
def open_executor(scheduler: str | None) -> Iterator[Any]:
    """An executor for ``scheduler``: None runs in this process; ``local`` or ``local:N`` starts a Dask
    LocalCluster of N single-threaded worker processes (default: one per core); anything else is the address
    of a running Dask scheduler (``tcp://host:8786``)."""
    if scheduler is None:
        yield InProcess()
        return
    from distributed import Client, LocalCluster

    if scheduler == "local" or scheduler.startswith("local:"):
        count = scheduler.partition(":")[2]
        if count and (not count.isdigit() or int(count) < 1):
            raise BatchError(f"--scheduler local:N needs a positive number of workers, got {scheduler!r}")
        workers = int(count) if count else (os.cpu_count() or 1)
        # one thread per worker, numba's too: N workers on N cores, not N x cores threads. (Not NUMBA_NUM_THREADS:
        # numba re-reads it when it compiles and refuses a value other than the pool it started, in a worker.)
        env = {TASK_THREADS: "1", "OMP_NUM_THREADS": "1"}
        with (
            LocalCluster(  # type: ignore[no-untyped-call]
                n_workers=workers, threads_per_worker=1, processes=True, env=env, silence_logs=logging.ERROR
            ) as cluster,
            Client(cluster) as client,  # type: ignore[no-untyped-call]
        ):
            yield client
        return
    try:
        client = Client(scheduler, timeout="10s")  # type: ignore[no-untyped-call]
    except (OSError, TimeoutError) as exc:
        raise BatchError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    with client:
        yield client


# --- tasks (run on workers: module-level functions of plain values) ----------------------------------------------

TASK_THREADS = "SCANFUSE_BATCH_TASK_THREADS"


def _limit_threads() -> None:
    """Run this task's numba loops on at most $SCANFUSE_BATCH_TASK_THREADS threads (set per calling thread)."""
    value = os.environ.get(TASK_THREADS, "")
    if value.isdigit() and int(value) >= 1:
        import numba

        numba.set_num_threads(min(int(value), numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]


def scan_partial(
    source: str, order: int, *, voxel_size: float, fidelity: bool, sigma_mm: float | None, tile_cells: int
) -> dict[Tile, CellTable]:
    """One scan's contribution to the merged cloud, split by tile: its cells as ``scanfuse merge`` integrates
    them as scan number ``order`` (confidence-weighted, Sec. 6.2)."""
    from ingest import IngestError

    _limit_threads()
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


# A tile's table on disk: three arrays, their columns named in the group's attributes.
INT_COLUMNS = ("keys", "count", "last_frame", "order")
SUM_COLUMNS = (
    "w",
    "w2",
    "s1_x",
    "s1_y",
    "s1_z",
    "omega_xx",
    "omega_xy",
    "omega_xz",
    "omega_yy",
    "omega_yz",
    "omega_zz",
)


def write_tile(out: str, tile: Tile, table: CellTable) -> tuple[Tile, int, int]:
    """Write a tile's merged table to ``out/cells.zarr/<tile>`` (replacing it); (tile, cells, observations)."""
    import zarr

    group: Any = zarr.open_group(str(Path(out) / CELLS), mode="a").require_group(tile_name(tile))
    ints = np.stack([table.keys, table.count, table.last_frame, table.order], axis=1).astype(np.int64)
    sums = np.concatenate([table.w[:, None], table.w2[:, None], table.s1, table.omega], axis=1)
    group.create_array("ints", data=ints, overwrite=True)
    group.create_array("sums", data=sums, overwrite=True)
    group.create_array("hint", data=np.ascontiguousarray(table.hint), overwrite=True)
    group.attrs.update({"cells": len(table), "ints": list(INT_COLUMNS), "sums": list(SUM_COLUMNS), "hint": "xyz"})
    return tile, len(table), int(table.count.sum())


def read_tile(out: str, tile: Tile, *, voxel_size: float, store_id: str = "") -> CellTable | None:
    """The merged table of one tile, or None when the tile holds no cells. Tables are cached per process
    (the maps of neighbouring tiles read the same tiles), keyed by the store's id."""
    return _read_tile_cached(out, tile, voxel_size, store_id)


@functools.lru_cache(maxsize=64)
def _read_tile_cached(out: str, tile: Tile, voxel_size: float, store_id: str) -> CellTable | None:
    import zarr

    try:
        group: Any = zarr.open_group(str(Path(out) / CELLS / tile_name(tile)), mode="r")
        ints, sums, hint = group["ints"][:], group["sums"][:], group["hint"][:]
    except (FileNotFoundError, KeyError):
        return None
    if ints.ndim != 2 or ints.shape[1] != len(INT_COLUMNS) or sums.shape != (len(ints), len(SUM_COLUMNS)):
        raise BatchError(f"{out}: tile {tile_name(tile)} has arrays of the wrong shape")
    arrays = {
        "keys": ints[:, 0], "count": ints[:, 1], "last_frame": ints[:, 2], "order": ints[:, 3],
        "w": sums[:, 0], "w2": sums[:, 1], "s1": sums[:, 2:5], "omega": sums[:, 5:11], "hint": hint,
    }  # fmt: skip
    try:
        return table_from_arrays(arrays, voxel_size=voxel_size)
    except ValueError as exc:
        raise BatchError(f"{out}: tile {tile_name(tile)}: {exc}") from None


def map_tile(
    out: str, tile: Tile, maps: str | None = None, *, index: dict[str, Any], occupied: frozenset[Tile]
) -> dict[str, Any]:
    """Fits of one tile's cells and its chunk of the map volumes (written into the Zarr group ``maps``, by
    default the store's maps.zarr), from the tile and its halo of the store ``out`` (see module)."""
    import zarr

    _limit_threads()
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
        snapshot = FusedCloud.from_table(cells, scale=CLOUD_SCALE).snapshot()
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


# --- geometry of tiles and samples ------------------------------------------------------------------------------


def tile_name(tile: Tile) -> str:
    return f"t_{tile[0]}_{tile[1]}_{tile[2]}"


def map_halo_cells(scale: float) -> int:
    """Cells around a tile whose fits the tile's maps need: the kernels reach DEFAULT_CUTOFF * scale cells from
    a cell's mean (anywhere inside its cell), plus one ring for those cells' own 26-neighbourhoods (Eq. 8)."""
    return int(np.ceil(DEFAULT_CUTOFF * scale)) + 2


def tile_samples(tile: Tile, *, tile_cells: int, stride: int, voxel_size: float) -> NDArray[np.float64]:
    """(S^3, 3) map samples of a tile, S = tile_cells / stride: the centres of every stride-th cell, x fastest
    last (C order of the volume's (x, y, z) axes)."""
    lower, _ = tile_box(tile, tile_cells=tile_cells)
    axis = np.arange(0, tile_cells, stride)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return np.asarray((lower + grid + 0.5) * voxel_size, dtype=np.float64)


# --- the two commands --------------------------------------------------------------------------------------------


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
    """Merge scans into a tiled cell store at ``out`` (see module); equal to ``scanfuse merge`` of ``sources``
    in that order. Nothing is left at ``out`` when a scan fails; an existing store is replaced only with
    ``overwrite``."""
    start = time.perf_counter()
    if not sources:
        raise BatchError("batch merge needs at least one scan")
    missing = [str(path) for path in sources if not path.exists()]
    if missing:
        raise BatchError(f"no such scan: {', '.join(missing[:5])}" + (" ..." if len(missing) > 5 else ""))
    if not voxel_size > 0:
        raise BatchError(f"the voxel size must be positive, got {voxel_size}")
    if int(tile_cells) != tile_cells or tile_cells < 8:
        raise BatchError(f"tiles must be at least 8 cells across, got {tile_cells}")
    import zarr

    staging = _staging(out, overwrite=overwrite)
    zarr.open_group(str(staging / CELLS), mode="w")  # the root, before workers add their tiles to it
    report = progress or (lambda stage, done, total: None)
    options = {"voxel_size": voxel_size, "fidelity": fidelity, "sigma_mm": sigma_mm, "tile_cells": int(tile_cells)}
    writes: list[Any] = []  # cancelled if the job fails, so no task writes into the removed staging folder
    try:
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
                pending.append(_settled(executor, executor.submit(pick_tile, partial, tile)))
                if len(pending) == FAN_IN:  # reduce while scans come in: no tile waits with more tables than this
                    pending[:] = [_settled(executor, executor.submit(reduce_tables, *pending))]
            del partial  # Dask frees the scan's cells once its picks ran
            report("scans", done, len(sources))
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
        tiles.sort(key=lambda item: item["tile"])
        index = {
            "format": FORMAT,
            "id": uuid.uuid4().hex,
            "voxel_size": voxel_size,
            "tile_cells": int(tile_cells),
            "fidelity": fidelity,
            "scale": CLOUD_SCALE,
            "inputs": [str(path) for path in sources],
            "cells": sum(item["cells"] for item in tiles),
            "observations": sum(item["observations"] for item in tiles),
            "tiles": tiles,
        }
        (staging / INDEX).write_text(json.dumps(index, indent=1) + "\n")
        _publish(staging, out)
    except BaseException:
        if hasattr(executor, "cancel"):
            executor.cancel(writes)
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return MergeResult(
        out=out,
        scans=len(sources),
        tiles=len(tiles),
        cells=index["cells"],
        observations=index["observations"],
        seconds=time.perf_counter() - start,
    )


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
    import zarr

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
    tiles_array = np.asarray(volume_tiles, np.int64).reshape(-1, 3)
    origin = tiles_array.min(axis=0) if len(tiles_array) else np.zeros(3, np.int64)
    span = (tiles_array.max(axis=0) - origin + 1) if len(tiles_array) else np.zeros(3, np.int64)
    side = edge // int(stride)
    voxel = float(index["voxel_size"])
    maps_meta: dict[str, Any] = {
        "stride": int(stride),
        "origin_tile": [int(v) for v in origin],
        "step_m": voxel * stride,
        "origin_m": [float(v) for v in (origin * edge + 0.5) * voxel],
        "scale": CLOUD_SCALE,
    }
    index = {**index, "maps": maps_meta}
    target = out / MAPS
    staging = out / f".{MAPS}.partial"  # the previous maps stay until these are whole
    shutil.rmtree(staging, ignore_errors=True)
    store: Any = zarr.open_group(str(staging), mode="w")
    store.attrs.update({"format": FORMAT, **maps_meta})
    for name, meaning in (("likelihood", "F_P of Eq. 5"), ("confidence_map", "C_P of Eq. 6, larger = less sure")):
        array = store.create_array(
            name, shape=tuple(int(v) * side for v in span), chunks=(side, side, side), dtype="f4", fill_value=0.0
        )
        array.attrs.update({"meaning": meaning, "axes": ["x", "y", "z"], **maps_meta})
    store.require_group("fits")
    report = progress or (lambda stage, done, total: None)
    futures = [
        executor.submit(map_tile, str(out), tile, str(staging), index=index, occupied=occupied) for tile in volume_tiles
    ]
    results = []
    report("maps", 0, len(futures))
    try:
        for done, future in enumerate(completed(executor, futures), start=1):
            results.append(future.result())
            report("maps", done, len(futures))
    except BaseException:
        if hasattr(executor, "cancel"):
            executor.cancel(futures)
        shutil.rmtree(staging, ignore_errors=True)
        raise
    summary = {
        **maps_meta,
        "tiles": len(volume_tiles),
        "cells": sum(item["cells"] for item in results),
        "samples": len(volume_tiles) * side**3,
        "shape": [int(v) * side for v in span],
    }
    (staging / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    _publish(staging, target)
    return MapsResult(
        out=target,
        tiles=len(volume_tiles),
        cells=summary["cells"],
        samples=summary["samples"],
        seconds=time.perf_counter() - start,
    )


def read_index(out: Path) -> dict[str, Any]:
    """The index of a batch store, or BatchError naming what is wrong."""
    path = out / INDEX
    try:
        index = json.loads(path.read_text())
    except FileNotFoundError:
        raise BatchError(f"{out} is not a batch store (no {INDEX}); write one with scanfuse batch merge") from None
    except (OSError, ValueError) as exc:
        raise BatchError(f"cannot read {path}: {exc}") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT:
        raise BatchError(f"{path} is not a {FORMAT} index")
    return index


def read_cells(out: Path) -> CellTable:
    """Every tile's merged table of a store as one table (for stores that fit in memory: export, checks)."""
    index = read_index(out)
    voxel = float(index["voxel_size"])
    tables = [
        read_tile(str(out), tuple(item["tile"]), voxel_size=voxel, store_id=index["id"]) for item in index["tiles"]
    ]
    missing = [item["tile"] for item, table in zip(index["tiles"], tables, strict=True) if table is None]
    if missing:
        raise BatchError(f"{out}: the index lists tiles that are not in {CELLS}: {missing[:5]}")
    return merge_tables([table for table in tables if table is not None] or [empty_table(voxel)])


def read_fits(out: Path) -> dict[str, NDArray[Any]]:
    """Every tile's fits of ``out/maps.zarr`` concatenated and sorted by key (arrays of the merged cells)."""
    import zarr

    if not (out / MAPS / "summary.json").is_file():  # written last: maps.zarr without it is an unfinished run
        raise BatchError(f"{out} has no finished maps; run scanfuse batch maps {out}")
    group: Any = zarr.open_group(str(out / MAPS / "fits"), mode="r")
    parts: dict[str, list[NDArray[Any]]] = {}
    for name in sorted(group.group_keys()):
        for array in group[name].array_keys():
            parts.setdefault(array, []).append(group[name][array][:])
    if not parts:
        return {}
    joined = {name: np.concatenate(values) for name, values in parts.items()}
    rows = np.argsort(joined["keys"], kind="stable")
    return {name: values[rows] for name, values in joined.items()}


def _staging(out: Path, *, overwrite: bool) -> Path:
    if out.exists() and not out.is_dir():
        raise BatchError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise BatchError(f"{out} is not empty; pass --overwrite to replace it")
    staging = out.with_name(f".{out.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    return staging


def _publish(staging: Path, out: Path) -> None:
    """Replace ``out`` by the finished ``staging`` folder (the old store stays until the new one is whole)."""
    if out.exists():
        old = out.with_name(f".{out.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        staging.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        staging.rename(out)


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
