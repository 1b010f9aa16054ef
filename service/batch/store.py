"""A batch store on disk: ``DIR/index.json``, each tile's merged cell table in ``DIR/cells.zarr/<tile>``, the
maps in ``DIR/maps.zarr``; written into a staging folder and published whole."""

from __future__ import annotations

import functools
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.cell_tables import CellTable, Tile, empty_table, merge_tables, table_from_arrays

FORMAT = "scanfuse-batch/1"
INDEX = "index.json"
CELLS = "cells.zarr"
MAPS = "maps.zarr"


class BatchError(ValueError):
    """A batch job that cannot run or failed: the message names the input or the output."""


# A tile's table on disk: three arrays, their columns named in the group's attributes.
INT_COLUMNS = ("keys", "count", "last_frame", "order")
SUM_COLUMNS = (
    "w",
    "w2",
    "s1_x",
    "s1_y",
    "s1_z",
    "m2_xx",
    "m2_xy",
    "m2_xz",
    "m2_yy",
    "m2_yz",
    "m2_zz",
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
    sums = np.concatenate([table.w[:, None], table.w2[:, None], table.s1, table.m2, table.omega], axis=1)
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
    if sums.ndim == 2 and sums.shape[1] == len(SUM_COLUMNS) - 6:
        raise BatchError(
            f"{out}: tile {tile_name(tile)} was written by a scanfuse whose cells kept no second moments (before "
            "issue 16's statistic): merge the scans into a new store"
        )
    if ints.ndim != 2 or ints.shape[1] != len(INT_COLUMNS) or sums.shape != (len(ints), len(SUM_COLUMNS)):
        raise BatchError(f"{out}: tile {tile_name(tile)} has arrays of the wrong shape")
    arrays = {
        "keys": ints[:, 0], "count": ints[:, 1], "last_frame": ints[:, 2], "order": ints[:, 3],
        "w": sums[:, 0], "w2": sums[:, 1], "s1": sums[:, 2:5], "m2": sums[:, 5:11], "omega": sums[:, 11:17],
        "hint": hint,
    }  # fmt: skip
    try:
        return table_from_arrays(arrays, voxel_size=voxel_size)
    except ValueError as exc:
        raise BatchError(f"{out}: tile {tile_name(tile)}: {exc}") from None


def tile_name(tile: Tile) -> str:
    return f"t_{tile[0]}_{tile[1]}_{tile[2]}"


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


def staging_folder(out: Path, *, overwrite: bool) -> Path:
    if out.exists() and not out.is_dir():
        raise BatchError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise BatchError(f"{out} is not empty; pass --overwrite to replace it")
    staging = out.with_name(f".{out.name}.partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    return staging


def publish(staging: Path, out: Path) -> None:
    """Replace ``out`` by the finished ``staging`` folder (the old store stays until the new one is whole)."""
    if out.exists():
        old = out.with_name(f".{out.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        staging.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        staging.rename(out)
