"""Region queries on a 1 M-cell real cloud: a fresh query beside an update that relabels only what changed.

    .venv/bin/python benchmarks/bench_regions.py [--repeats 5] [--baseline GIT_REF]

The cloud: frames of the shipped recording (7-Scenes kitchen, Kinect) fused at 5 mm cells until it holds a million
(issue 18's "region query on a 1M-cell real cloud"). Cases, each timed as ``low_confidence_regions`` (a fresh
query, every cell labelled; what the service did before) and as ``update_regions`` from the state of the query
before (what a session does now), on the same snapshot, side by side; both match ids against the query before:

- ``unchanged``: the same snapshot again (a second client, a page reload);
- ``local``: the next frame's points within 12.5 cm of one of its points fused (a station rescanning a spot),
  then a full snapshot (statistics refreshed);
- ``frame``: the next frame fused whole (this recording's camera sees most of the kitchen in every frame).

Medians over ``--repeats`` (each local and frame repeat starts from a fresh query's state and a cloud with one
frame more). ``--baseline REF`` also times fusion/regions.py as it was at that git revision, on the same snapshots
in the same run (the two alternating which goes first), checks that it finds the same regions, and adds its times
and the ratios this / baseline. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path

import fusion
from fusion import low_confidence_regions, update_regions
from ingest import frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path

ROOT = Path(__file__).resolve().parent.parent


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    out = fn()
    return (time.perf_counter() - start) * 1e3, out


def baseline_module(ref: str) -> ModuleType:
    """fusion/regions.py as it was at git revision ``ref``, imported as a module of its own."""
    shown = subprocess.run(
        ["git", "show", f"{ref}:fusion/regions.py"], cwd=ROOT, capture_output=True, text=True, check=False
    )
    if shown.returncode != 0:
        raise SystemExit(f"--baseline {ref}: git show failed: {shown.stderr.strip()}")
    path = Path(tempfile.mkdtemp(prefix="scanfuse-baseline-")) / "regions_baseline.py"
    path.write_text(shown.stdout)
    spec = importlib.util.spec_from_file_location("regions_baseline", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"--baseline {ref}: cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules["regions_baseline"] = module
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--baseline", metavar="GIT_REF", help="also time fusion/regions.py at this revision")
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
    versions: dict[str, tuple[Callable[..., Any], Callable[..., Any]]] = {
        "this": (low_confidence_regions, update_regions)
    }
    if args.baseline:
        module = baseline_module(args.baseline)
        versions["baseline"] = (module.low_confidence_regions, module.update_regions)
    for fresh_query, update_fn in versions.values():
        fresh_query(snapshot)  # numba's cache load, first-call costs
        update_fn(snapshot, update_fn(snapshot))

    rows: dict[str, dict[str, list[float]]] = {}

    def record(case: str, version: str, fresh_ms: float, update_ms: float) -> None:
        row = rows.setdefault(case, {})
        row.setdefault(f"{version} fresh", []).append(fresh_ms)
        row.setdefault(f"{version} update", []).append(update_ms)

    def facts(case: str, relabelled: int, cells: int, regions: int) -> None:
        row = rows.setdefault(case, {})
        for key, value in (("relabelled", relabelled), ("cells", cells), ("regions", regions)):
            row.setdefault(key, []).append(float(value))

    def measure(case: str, repeat: int, before: Any, after: Any) -> None:
        """Both versions on the same snapshots, the first one alternating; they must find the same regions."""
        found_by: dict[str, list[bytes]] = {}
        names = list(versions) if repeat % 2 == 0 else list(versions)[::-1]
        for version in names:
            fresh_query, update_fn = versions[version]
            state = update_fn(before)
            update_ms, updated = timed(lambda: update_fn(after, state))  # noqa: B023 - called at once
            fresh_ms, found = timed(lambda: fresh_query(after, previous=list(state.regions)))  # noqa: B023
            cells = [r.cells.tobytes() for r in found]
            if [r.cells.tobytes() for r in updated.regions] != cells:
                raise SystemExit(f"{case} ({version}): the updated regions differ from a fresh query's")
            found_by[version] = cells
            record(case, version, fresh_ms, update_ms)
            if version == "this":
                facts(case, updated.relabelled_cells, len(after), len(found))
        if len({tuple(cells) for cells in found_by.values()}) > 1:
            raise SystemExit(f"{case}: this version and the baseline find different regions")

    for repeat in range(args.repeats):
        measure("unchanged", repeat, snapshot, snapshot)

    rng = np.random.default_rng(0)
    for case in ("local", "frame"):
        for repeat in range(args.repeats):
            before = cloud.snapshot()
            p = points[used % len(points)]
            used += 1
            if case == "local":
                centre = p.points[rng.integers(len(p.points))]
                keep = np.all(np.abs(p.points - centre) < 0.125, axis=1)
                cloud.integrate(p.points[keep], p.covariances[keep], viewpoint=p.viewpoint)
            else:
                cloud.integrate(p.points, p.covariances, viewpoint=p.viewpoint)
            measure(case, repeat, before, cloud.snapshot())

    baseline = f" and fusion/regions.py at {args.baseline} (baseline), alternating" if args.baseline else ""
    lines = [
        f"Machine: {machine()}; {datetime.date.today().isoformat()}; the shipped recording at 5 mm cells "
        f"({len(snapshot)} cells to start with), medians of {args.repeats} repeats per case; this tree{baseline}.",
        "",
    ]
    header = (
        "| case | cells | regions | cells relabelled | fresh query (`low_confidence_regions`) "
        "| update (`update_regions`) | fresh / update |"
    )
    rule = "|---|---:|---:|---:|---:|---:|---:|"
    if args.baseline:
        header += " baseline fresh | baseline update | fresh, this / baseline | update, this / baseline |"
        rule += "---:|---:|---:|---:|"
    lines += [header, rule]
    for case, row in rows.items():
        med = {key: statistics.median(values) for key, values in row.items()}
        fresh, update = med["this fresh"], med["this update"]
        line = (
            f"| {case} | {med['cells']:,.0f} | {med['regions']:,.0f} | {med['relabelled']:,.0f} "
            f"({med['relabelled'] / med['cells']:.0%}) | {fresh:.0f} ms | {update:.0f} ms | {fresh / update:.1f} |"
        )
        if args.baseline:
            old_fresh, old_update = med["baseline fresh"], med["baseline update"]
            line += f" {old_fresh:.0f} ms | {old_update:.0f} ms | {fresh / old_fresh:.2f} | {update / old_update:.2f} |"
        lines.append(line)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
