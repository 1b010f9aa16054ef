"""Where to scan next: surface coverage against views taken, the planner beside random views and other planners.

    .venv/bin/python benchmarks/bench_next_views.py [--seeds 5] [--figure docs/images/next-views-coverage.png]

A simulated station (``service.simulation``: a stereo camera rendering the mesh with Open3D's RaycastingScene,
the frames fused in a ScanSession as a server fuses them) scans the shared Stanford bunny (``bun_zipper.ply``,
../shared/data) at 2 mm cells, from the same first view each time, moving after each frame as the strategy says:

- ``next-views``: the planner (``fusion.next_best_views``: uncertainty drop + frontier revealed),
- ``unobserved``: the same ray casting scoring the unobserved voxels a view sees (Isler et al. 2016's volumetric
  information gain, also Delmerico et al. 2018's comparison),
- ``regions``: the first low-confidence region's suggested view (its centroid plus the standoff along its normal:
  the heuristic the planner replaces),
- ``random``: uniformly random positions of the workspace looking at the object.

Two scenes: the bunny alone (views on a sphere around it; goal 97 % coverage, at most 30 views) and the bunny in an
open box whose walls occlude it (views on the upper hemisphere; goal 85 %, at most 60 views). Coverage: the share
of 20 000 area-uniform samples of the bunny within 1.5 cells of a fused cell. Each strategy runs with several seeds
(the sensor noise; random views also take their positions from it); the table gives the median views to the goal
and its ratio to random's. Then the planner's time for one suggestion on a real cloud of >= 1 M cells (the shipped
recording at 5 mm).
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import time
from pathlib import Path

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from ingest.sources.simulated import SimulatedCamera, mesh_scene
from service.pipeline import ScanSession
from service.planning import plan_next_views
from service.runtime import limit_blas_threads
from service.settings import PlannerSettings
from service.simulation import SEEN_VOXEL_CELLS, Station, default_radius, simulate_in_process, views_to_goal

BUNNY = Path(__file__).resolve().parents[2] / "shared/data/stanford-bunny-scans/reconstruction/bun_zipper.ply"
SCENES = {  # name: (box, workspace, goal, most views)
    "bunny": (False, "sphere", 0.97, 30),
    "bunny in a box": (True, "hemisphere", 0.85, 60),
}
STRATEGIES = ("next-views", "unobserved", "regions", "random")
VOXEL_M = 0.002


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="seeds per strategy (default 5)")
    parser.add_argument("--mesh", type=Path, default=BUNNY)
    parser.add_argument("--figure", type=Path, default=None, help="write the coverage curves here (PNG)")
    parser.add_argument("--repeats", type=int, default=5, help="timings of the 1M-cell suggestion")
    parser.add_argument("--curves", type=Path, default=None, help="write every run's coverage curve here (JSON)")
    args = parser.parse_args()
    limit_blas_threads()
    if not args.mesh.is_file():
        raise SystemExit(f"{args.mesh} not found: the bunny comes with ../shared/data")

    curves: dict[tuple[str, str], list[list[float]]] = {}
    rows = []
    for scene_name, (box, workspace, goal, most) in SCENES.items():
        scene = mesh_scene(args.mesh, box=box)
        needed: dict[str, list[float]] = {}
        for strategy in STRATEGIES:
            runs, plan_ms = [], []
            for seed in range(args.seeds):
                station = Station(SimulatedCamera(scene, seed=seed), workspace=workspace,
                                  radius_m=default_radius(scene), seed=seed)  # fmt: skip
                steps = simulate_in_process(station, strategy=strategy, views=most, voxel_size=VOXEL_M, goal=goal)
                runs.append([s.coverage for s in steps])
                plan_ms += [1e3 * s.plan_s for s in steps[:-1]]
                reached = views_to_goal(steps, goal)
                needed.setdefault(strategy, []).append(float(reached) if reached is not None else float("inf"))
                print(
                    f"{scene_name} {strategy} seed {seed}: {reached} views, final {steps[-1].coverage:.3f}", flush=True
                )
            curves[(scene_name, strategy)] = runs
            rows.append((scene_name, goal, most, strategy, needed[strategy], statistics.median(plan_ms or [0.0])))
        random_median = statistics.median(needed["random"])
        for i, row in enumerate(rows):
            if row[0] == scene_name:
                rows[i] = (*row, statistics.median(row[4]) / random_median)

    big_cells, times, grid_s = suggestion_times(args.repeats)
    day = datetime.date.today().isoformat()
    print(f"\n### Next views (issue 19) — {day}\n")
    print(f"Machine: {machine()}. `benchmarks/bench_next_views.py --seeds {args.seeds}`; the simulated station's "
          f"planner settings ({SEEN_VOXEL_CELLS}-cell seen-empty voxels, 64x48 rays, "
          f"{PlannerSettings().positions} positions x 3 aims), 2 mm cells, one frame per view.\n")  # fmt: skip
    print("| scene | goal | strategy | views to the goal (median; each seed) | / random | coverage after 3 / 5 / 10 / "
          "20 views (median) | suggestion ms (median) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for scene_name, goal, most, strategy, counts, plan, ratio in rows:
        each = ", ".join("-" if c == float("inf") else f"{c:.0f}" for c in counts)
        median = statistics.median(counts)
        shown = f">{most}" if median == float("inf") else f"{median:.0f}"
        after = " / ".join(f"{coverage_after(curves[(scene_name, strategy)], n):.3f}" for n in (3, 5, 10, 20))
        print(f"| {scene_name} | {goal:.0%} | {strategy} | {shown} ({each}) | {ratio:.2f} | {after} | {plan:.0f} |")
    print(f"\nOne suggestion (k = 1) on the shipped recording fused at 5 mm ({big_cells:,} cells): median "
          f"{1e3 * statistics.median(times[1]):.0f} ms of {args.repeats}, k = 3: "
          f"{1e3 * statistics.median(times[3]):.0f} "
          f"ms; of which the occupancy grid {1e3 * grid_s:.0f} ms (target <= 200 ms).")  # fmt: skip
    print("`-` marks a seed that did not reach the goal within the views allowed (counted as infinite).")
    if args.curves is not None:
        args.curves.write_text(json.dumps({f"{k[0]}/{k[1]}": v for k, v in curves.items()}) + "\n")
    if args.figure is not None:
        draw(curves, args.figure)
        print(f"\nCurves: {args.figure}")


def coverage_after(runs: list[list[float]], views: int) -> float:
    """The median over runs of the coverage after ``views`` views (a run that reached the goal before keeps its
    last coverage: it would only have grown)."""
    return statistics.median(run[min(views, len(run)) - 1] for run in runs)


def suggestion_times(repeats: int) -> tuple[int, dict[int, list[float]], float]:
    """(cells, {k: seconds of each suggestion}, seconds of the occupancy grid) on the recording at 5 mm."""
    from fusion.next_views import occupancy_grid

    options = PlannerSettings().model_dump()
    options["seen_voxel_cells"] = SEEN_VOXEL_CELLS  # as measured in the table (a server's default is coarser)
    scan = ScanSession(voxel_size=0.005, seen_voxel_cells=SEEN_VOXEL_CELLS)
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    while scan.cloud.cells < 1_000_000:
        for frame in frames:
            scan.add_frame(frame)
            if scan.cloud.cells >= 1_000_000:
                break
        else:
            break  # the recording holds fewer: report what there is
    snapshot = scan.snapshot()
    options["workspace"] = "free"
    times: dict[int, list[float]] = {1: [], 3: []}
    for k in times:
        plan_next_views(scan, snapshot, k=k, options=options)  # compile / warm
        for _ in range(repeats):
            start = time.perf_counter()
            plan_next_views(scan, snapshot, k=k, options=options)
            times[k].append(time.perf_counter() - start)
    if scan.seen is None or scan.missed is None:
        raise SystemExit("the session has no seen-empty layers")
    keys = np.concatenate([scan.seen.keys(), scan.missed.keys()])
    start = time.perf_counter()
    occupancy_grid(snapshot, seen_empty_keys=keys, seen_voxel_m=scan.seen.voxel_size)
    return scan.cloud.cells, times, time.perf_counter() - start


def draw(curves: dict[tuple[str, str], list[list[float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SCENES), figsize=(10, 3.6), dpi=100)
    colours = {"next-views": "tab:blue", "unobserved": "tab:orange", "regions": "tab:green", "random": "tab:gray"}
    for ax, (scene_name, (_box, _ws, goal, most)) in zip(axes, SCENES.items(), strict=True):
        for strategy in STRATEGIES:
            for i, run in enumerate(curves[(scene_name, strategy)]):
                ax.plot(range(1, len(run) + 1), run, color=colours[strategy], alpha=0.8, lw=1.2,
                        label=strategy if i == 0 else None)  # fmt: skip
        ax.axhline(goal, color="k", lw=0.8, ls="--")
        ax.set(title=scene_name, xlabel="views", ylabel="coverage", xlim=(1, most), ylim=(0, 1))
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)


if __name__ == "__main__":
    main()
