"""Region queries on a 1 M-cell real cloud: a fresh query beside an update that relabels only what changed.

    .venv/bin/python benchmarks/bench_regions.py [--repeats 5]

The cloud: frames of the shipped recording (7-Scenes kitchen, Kinect) fused at 5 mm cells until it holds a million
(issue 18's "region query on a 1M-cell real cloud"). Cases, each timed as ``low_confidence_regions`` (a fresh
query, every cell labelled; what the service did before) and as ``update_regions`` from the state of the query
before (what a session does now), on the same snapshot, side by side; both match ids against the query before:

- ``unchanged``: the same snapshot again (a second client, a page reload);
- ``local``: the next frame's points within 12.5 cm of one of its points fused (a station rescanning a spot),
  then a full snapshot (statistics refreshed);
- ``frame``: the next frame fused whole (this recording's camera sees most of the kitchen in every frame).

Medians over ``--repeats`` (each local and frame repeat starts from a fresh query's state and a cloud with one
frame more). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path

import fusion
from fusion import low_confidence_regions, update_regions
from ingest import frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    out = fn()
    return (time.perf_counter() - start) * 1e3, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    points = [frame_to_points(frame, max_depth_m=8.0) for frame in frames]
    cloud = fusion.FusedCloud(0.005)
    used = 0
    while cloud.cells < 1_000_000:
        p = points[used % len(points)]
        cloud.integrate(p.points, p.covariances, viewpoint=p.viewpoint)
        used += 1
    snapshot = cloud.snapshot()
    low_confidence_regions(snapshot)  # numba's cache load, first-call costs
    update_regions(snapshot, update_regions(snapshot))

    rows: dict[str, dict[str, list[float]]] = {}

    def record(case: str, fresh_ms: float, update_ms: float, relabelled: int, cells: int, regions: int) -> None:
        row = rows.setdefault(case, {"fresh": [], "update": [], "relabelled": [], "cells": [], "regions": []})
        for key, value in (("fresh", fresh_ms), ("update", update_ms), ("relabelled", relabelled), ("cells", cells)):
            row[key].append(float(value))
        row["regions"].append(float(regions))

    state = update_regions(snapshot)
    for _ in range(args.repeats):
        fresh_ms, found = timed(lambda: low_confidence_regions(snapshot, previous=list(state.regions)))
        update_ms, again = timed(lambda: update_regions(snapshot, state))
        record("unchanged", fresh_ms, update_ms, again.relabelled_cells, len(snapshot), len(found))

    rng = np.random.default_rng(0)
    for case in ("local", "frame"):
        for _ in range(args.repeats):
            before = cloud.snapshot()
            state = update_regions(before)
            p = points[used % len(points)]
            used += 1
            if case == "local":
                centre = p.points[rng.integers(len(p.points))]
                keep = np.all(np.abs(p.points - centre) < 0.125, axis=1)
                cloud.integrate(p.points[keep], p.covariances[keep], viewpoint=p.viewpoint)
            else:
                cloud.integrate(p.points, p.covariances, viewpoint=p.viewpoint)
            after = cloud.snapshot()
            update_ms, updated = timed(lambda: update_regions(after, state))  # noqa: B023 - called at once
            fresh_ms, found = timed(lambda: low_confidence_regions(after, previous=list(state.regions)))  # noqa: B023
            if [r.cells.tobytes() for r in updated.regions] != [r.cells.tobytes() for r in found]:
                raise SystemExit(f"{case}: the updated regions differ from a fresh query's")
            record(case, fresh_ms, update_ms, updated.relabelled_cells, len(after), len(found))

    lines = [
        f"Machine: {machine()}; {datetime.date.today().isoformat()}; the shipped recording at 5 mm cells "
        f"({len(snapshot)} cells to start with), medians of {args.repeats} repeats per case.",
        "",
        "| case | cells | regions | cells relabelled | fresh query (`low_confidence_regions`) "
        "| update (`update_regions`) | fresh / update |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for case, row in rows.items():
        fresh, update = statistics.median(row["fresh"]), statistics.median(row["update"])
        relabelled, cells = statistics.median(row["relabelled"]), statistics.median(row["cells"])
        lines.append(
            f"| {case} | {cells:,.0f} | {statistics.median(row['regions']):,.0f} | {relabelled:,.0f} "
            f"({relabelled / cells:.0%}) | {fresh:.0f} ms | {update:.0f} ms | {fresh / update:.1f} |"
        )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
