"""``scanfuse batch merge`` / ``scanfuse batch maps``: scan archives merged, and their maps computed, tile by tile
on Dask or in this process (see :mod:`service.batch`)."""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.cli.common import Commands, add_merge_options, fail

if TYPE_CHECKING:
    from service.cli.progress import Progress
    from service.settings import Settings


def add_parser(commands: Commands) -> None:
    batch = commands.add_parser(
        "batch", help="merge scan archives and compute their maps tile by tile, on Dask or in this process"
    )
    batch_commands = batch.add_subparsers(dest="batch_command", required=True)
    merge = batch_commands.add_parser(
        "merge", help="merge scans into a tiled cell store (Zarr); equals scanfuse merge of the same scans"
    )
    merge.add_argument(
        "scans", type=Path, nargs="+", help="recordings, dataset folders, PLY files, or folders of recordings"
    )
    merge.add_argument("--out", type=Path, required=True, help="store folder to write")
    add_merge_options(merge)
    merge.add_argument(
        "--tile-cells", type=int, default=None, help="tile edge in cells (default 64, SCANFUSE_BATCH__TILE_CELLS)"
    )
    merge.add_argument("--overwrite", action="store_true", help="replace an existing store")
    maps = batch_commands.add_parser(
        "maps", help="per-cell fits and likelihood/confidence volumes of a store, tile by tile (Zarr)"
    )
    maps.add_argument("store", type=Path, help="store folder written by scanfuse batch merge")
    maps.add_argument("--stride", type=int, default=None, help="volumes sample every stride-th cell centre (default 2)")
    for command, job in ((merge, _merge), (maps, _maps)):
        command.add_argument(
            "--scheduler",
            default=None,
            help="Dask scheduler address (tcp://host:8786), or local[:N] for a local cluster of N workers "
            "(default SCANFUSE_BATCH__SCHEDULER; none: the job runs in this process)",
        )
        command.set_defaults(func=functools.partial(run, job=job))


def run(args: argparse.Namespace, *, job: Callable[..., str]) -> int:
    """Open the executor, run ``job`` (_merge or _maps) on it with a progress bar, print its last line."""
    from service.batch import BatchError, open_executor
    from service.cli.progress import Progress
    from service.settings import Settings

    name = f"scanfuse batch {args.batch_command}"
    settings = Settings()
    scheduler = args.scheduler if args.scheduler is not None else settings.batch.scheduler
    try:
        with open_executor(scheduler) as executor, Progress(name) as progress:
            where = "in this process" if scheduler is None else f"on Dask ({scheduler})"
            sys.stdout.write(f"{name}: running {where}\n")
            if executor.dashboard_link:
                sys.stdout.write(f"{name}: Dask dashboard at {executor.dashboard_link}\n")
            sys.stdout.flush()
            done = job(args, settings, executor=executor, progress=progress)
    except (BatchError, OSError) as exc:
        return fail(name, str(exc))
    sys.stdout.write(done)
    return 0


def _merge(args: argparse.Namespace, settings: Settings, *, executor: Any, progress: Progress) -> str:
    from service.batch import batch_merge, iter_sources

    merged = batch_merge(
        iter_sources(args.scans),
        args.out,
        executor=executor,
        voxel_size=args.voxel if args.voxel is not None else settings.fusion.voxel_size_m,
        fidelity=settings.fusion.fidelity and not args.no_fidelity,
        sigma_mm=args.sigma_mm,
        tile_cells=args.tile_cells if args.tile_cells is not None else settings.batch.tile_cells,
        overwrite=args.overwrite,
        progress=progress.stage,
    )
    return (
        f"done: {merged.scans} scans -> {merged.cells} cells ({merged.observations} observations) in "
        f"{merged.tiles} tiles, {merged.seconds:.1f} s -> {merged.out.resolve()}\n"
    )


def _maps(args: argparse.Namespace, settings: Settings, *, executor: Any, progress: Progress) -> str:
    from service.batch import batch_maps

    stride = args.stride if args.stride is not None else settings.batch.stride
    maps = batch_maps(args.store, executor=executor, stride=stride, progress=progress.stage)
    return (
        f"done: fits of {maps.cells} cells and {maps.samples} map samples in {maps.tiles} tiles, "
        f"{maps.seconds:.1f} s -> {maps.out.resolve()}\n"
    )
