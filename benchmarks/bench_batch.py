"""Issue 9 benchmark: ``scanfuse batch`` merge and maps on 10, 100 and 1000 copies of the bundled recording.

    .venv/bin/python benchmarks/bench_batch.py [--copies 10 100 1000] [--workers 1 2] [--voxel 0.05]
                                               [--repeats 3] [--stride 2] [--tile-cells 64]

The copies are the shipped 45-frame RedKitchen recording (real Kinect depth, 7-Scenes poses) moved by distinct
synthetic rigid poses (``ingest.recording.relocate_recording``: the streams are links, poses.txt is rewritten):
copy i sits on a grid of 2 m pitch, turned by a random angle about the vertical, so neighbouring copies overlap
the way scans of one large site do and the tile reductions have real work. Every run is a fresh Dask
LocalCluster of W single-threaded worker processes (``--workers``); the baseline is one process running what
``scanfuse merge`` runs (``fusion.reconstruction.fuse_scans`` of ``service.applications.load_scan``) on the same
copies, for the smallest copy count (it holds the whole cloud, which is what batch avoids).

Reported per (copies, workers): wall time of merge and of maps (medians of ``--repeats`` up to 10 copies; the
100- and 1000-copy runs are one repeat each, ~45 min in all on two cores), peak resident memory per worker
(sampled every 0.2 s with ``Client.run``), the task time per kind from Dask's task stream (what the projection
in docs/SCALING.md is built on), raw points, cells and tiles.
Prints a Markdown report.
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path

from ingest.recording import relocate_recording
from ingest.sample_data import DEFAULT_RECORDING, sample_path

PITCH_M = 2.0


def make_copies(folder: Path, count: int, *, seed: int = 9) -> list[Path]:
    rng = np.random.default_rng(seed)
    source = sample_path(DEFAULT_RECORDING)
    copies = []
    side = int(np.ceil(count ** (1 / 3)))
    for index in range(count):
        cell = np.array([index % side, (index // side) % side, index // (side * side)], dtype=float)
        angle = rng.uniform(0, 2 * np.pi)
        transform = np.eye(4)
        transform[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
        transform[:3, 3] = PITCH_M * cell
        copies.append(relocate_recording(source, folder / f"copy-{index:04d}", transform))
    return copies


def process_rss() -> int:
    import psutil

    return int(psutil.Process().memory_info().rss)


class MemorySampler:
    """Peak RSS per process, sampled in a background thread: ``sample()`` gives {name: bytes} (for a cluster,
    ``client.run(process_rss)``; for this process, ``{"self": process_rss()}``)."""

    def __init__(self, sample: Callable[[], dict[str, int]], period: float = 0.2) -> None:
        self.sample, self.period = sample, period
        self.peak: dict[str, int] = defaultdict(int)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                for name, value in self.sample().items():
                    self.peak[name] = max(self.peak[name], value)
            except Exception:  # a worker restarting between samples
                pass
            self._stop.wait(self.period)

    def __enter__(self) -> MemorySampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def task_seconds(stream: list[dict[str, Any]]) -> dict[str, tuple[int, float]]:
    """(count, total compute seconds) per task function, from Dask's task stream records."""
    totals: dict[str, list[float]] = defaultdict(list)
    for record in stream:
        name = str(record["key"]).split("-")[0].strip("('\"")
        for part in record.get("startstops", ()):
            if part["action"] == "compute":
                totals[name].append(part["stop"] - part["start"])
    return {name: (len(values), float(sum(values))) for name, values in totals.items()}


def run_batch(
    copies: list[Path], out: Path, *, workers: int, voxel: float, tile_cells: int, stride: int
) -> dict[str, Any]:
    from distributed import get_task_stream

    from service.batch import batch_maps, batch_merge, open_executor

    with open_executor(f"local:{workers}") as client:  # what scanfuse batch --scheduler local:N starts
        client.run(lambda: __import__("service.batch"))  # imports happen before the clock starts
        with MemorySampler(lambda: client.run(process_rss)) as memory, get_task_stream(client) as stream:
            start = time.perf_counter()
            merged = batch_merge(copies, out, executor=client, voxel_size=voxel, tile_cells=tile_cells, overwrite=True)
            merge_s = time.perf_counter() - start
            start = time.perf_counter()
            maps = batch_maps(out, executor=client, stride=stride)
            maps_s = time.perf_counter() - start
        return {
            "merge_s": merge_s,
            "maps_s": maps_s,
            "cells": merged.cells,
            "tiles": merged.tiles,
            "map_tiles": maps.tiles,
            "samples": maps.samples,
            "peak_rss": max(memory.peak.values(), default=0),
            "tasks": task_seconds(stream.data),
        }


def run_single(copies: list[Path], *, voxel: float) -> dict[str, Any]:
    """What scanfuse merge does, in this process: every scan loaded, then fused into one cloud."""
    from fusion.reconstruction import fuse_scans
    from service.applications import load_scan

    start = time.perf_counter()
    with MemorySampler(lambda: {"self": process_rss()}) as memory:
        snapshot = fuse_scans([load_scan(p, voxel=voxel, sigma_mm=None) for p in copies], voxel_size=voxel)
    peak = max(memory.peak.values(), default=process_rss())
    return {"merge_s": time.perf_counter() - start, "cells": len(snapshot), "peak_rss": peak}


def raw_points() -> int:
    from ingest import frame_to_points, open_source

    return sum(len(frame_to_points(f)) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--copies", type=int, nargs="+", default=[10, 100, 1000])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--voxel", type=float, default=0.05)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stride", type=int, default=2)
    parser.add_argument("--tile-cells", type=int, default=64)
    parser.add_argument("--big-workers", type=int, nargs="+", default=[2], help="worker counts for >= 1000 copies")
    args = parser.parse_args()

    points_per_copy = raw_points()
    rows: list[str] = []
    tasks_report: list[str] = []
    with tempfile.TemporaryDirectory(prefix="scanfuse-bench-batch-") as tmp:
        folder = Path(tmp)
        all_copies = make_copies(folder / "copies", max(args.copies))
        smallest = min(args.copies)
        single = [run_single(all_copies[:smallest], voxel=args.voxel) for _ in range(args.repeats)]
        single_s = statistics.median(r["merge_s"] for r in single)
        rows.append(
            f"| {smallest} | one process (scanfuse merge) | {single_s:.1f} | - | "
            f"{max(r['peak_rss'] for r in single) / 2**20:.0f} | {single[0]['cells']:,} | - | 1.00 |"
        )
        for count in args.copies:
            copies = all_copies[:count]
            repeats = args.repeats if count <= 10 else 1
            worker_counts = args.big_workers if count >= 1000 else args.workers
            for workers in worker_counts:
                runs = [
                    run_batch(copies, folder / "store", workers=workers, voxel=args.voxel,
                              tile_cells=args.tile_cells, stride=args.stride)
                    for _ in range(repeats)
                ]  # fmt: skip
                merge_s = statistics.median(r["merge_s"] for r in runs)
                maps_s = statistics.median(r["maps_s"] for r in runs)
                vs_single = f"{single_s / merge_s * count / smallest:.2f}"
                rows.append(
                    f"| {count} | {workers} worker{'s' if workers > 1 else ''} | {merge_s:.1f} | {maps_s:.1f} | "
                    f"{max(r['peak_rss'] for r in runs) / 2**20:.0f} | {runs[0]['cells']:,} | "
                    f"{runs[0]['tiles']} / {runs[0]['map_tiles']} | {vs_single} |"
                )
                tasks = runs[0]["tasks"]
                line = ", ".join(
                    f"{name} {n} x {1000 * total / max(n, 1):.1f} ms" for name, (n, total) in sorted(tasks.items())
                )
                tasks_report.append(f"- {count} copies, {workers} workers: {line}")
                print(rows[-1], flush=True)
    today = datetime.date.today().isoformat()
    print(f"\n### Batch merge and maps on Dask ({today}; {machine()})\n")
    print(
        f"Copies of the bundled recording ({points_per_copy:,} raw points each) at {args.voxel * 100:g} cm cells, "
        f"tiles of {args.tile_cells} cells, maps sampled every {args.stride} cells. Medians of {args.repeats} "
        "runs up to 10 copies, one run above. Throughput vs one process: (copies / time) vs scanfuse merge's.\n"
    )
    print(
        "| copies | run | merge s | maps s | peak RSS per worker MiB | cells | tiles (merge / maps) "
        "| throughput vs one process |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    print("\n".join(rows))
    print("\nTask time per kind (count x mean compute time, from Dask's task stream):\n")
    print("\n".join(tasks_report))


if __name__ == "__main__":
    main()
