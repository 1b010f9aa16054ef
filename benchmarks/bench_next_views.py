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

Three scenes: the bunny alone (views on a sphere around it; goal 97 % coverage, at most 30 views), the bunny in an
open box whose walls occlude it (views on the upper hemisphere; goal 85 %, at most 60 views) and the bunny on a
cluttered table (``ingest.sources.simulated.cluttered_table``: eight boxes and cylinders around it; upper
hemisphere; goal 95 %, at most 60 views). Coverage: the share of 20 000 area-uniform samples of the bunny within
1.5 cells of a fused cell. Each strategy runs with several seeds (the sensor noise; random views also take their
positions from it); the table gives the median views to the goal and its ratio to random's. Then the time of one
suggestion on a real cloud of >= 1 M cells (the shipped recording at 5 mm): the snapshot the API takes and the
planner, with a server's seen-empty voxels and with the station's finer ones.
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from _machine import machine  # run as a script: benchmarks/ is on sys.path

from fusion.next_views import next_best_views, occupancy_grid
from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from ingest.sources.simulated import SimulatedCamera, mesh_scene
from service.pipeline import ScanSession
from service.planning import observation_variance, plan_next_views, planner_camera, planner_workspace
from service.runtime import limit_blas_threads
from service.settings import PlannerSettings
from service.simulation import SEEN_VOXEL_CELLS, Station, default_radius, simulate_in_process, views_to_goal

BUNNY = Path(__file__).resolve().parents[2] / "shared/data/stanford-bunny-scans/reconstruction/bun_zipper.ply"
SCENES = {  # name: (setting, workspace, goal, most views)
    "bunny": ("alone", "sphere", 0.97, 30),
    "bunny in a box": ("box", "hemisphere", 0.85, 60),
    "bunny on a cluttered table": ("table", "hemisphere", 0.95, 60),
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
    rows: list[tuple[Any, ...]] = []
    for scene_name, (setting, workspace, goal, most) in SCENES.items():
        scene = mesh_scene(args.mesh, box=setting == "box", table=setting == "table")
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

    big_cells, timings = suggestion_times(args.repeats)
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
    print("`-` marks a seed that did not reach the goal within the views allowed (counted as infinite).")
    candidates = 3 * PlannerSettings().positions * 3  # a free workspace: 3 radii x positions x 3 aims
    print(f"\nOne suggestion on the shipped recording fused at 5 mm ({big_cells:,} cells, free workspace: "
          f"{candidates} candidates), medians of {args.repeats} (target <= 200 ms):\n")  # fmt: skip
    print("| seen-empty voxels | snapshot ms | surface ms | occupancy grid ms | k = 1 ms | k = 3 ms | k = 1, every "
          "candidate in full ms | GET next_views: surface + k = 1 ms |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for label, ms in timings.items():
        print(f"| {label} | {ms['snapshot']:.0f} | {ms['surface']:.0f} | {ms['grid']:.0f} | {ms['k1']:.0f} | "
              f"{ms['k3']:.0f} | {ms['full']:.0f} | {ms['surface'] + ms['k1']:.0f} |")  # fmt: skip
    if args.curves is not None:
        args.curves.write_text(json.dumps({f"{k[0]}/{k[1]}": v for k, v in curves.items()}) + "\n")
    if args.figure is not None:
        draw(curves, args.figure)
        print(f"\nCurves: {args.figure}")


def coverage_after(runs: list[list[float]], views: int) -> float:
    """The median over runs of the coverage after ``views`` views (a run that reached the goal before keeps its
    last coverage: it would only have grown)."""
    return statistics.median(run[min(views, len(run)) - 1] for run in runs)


def suggestion_times(repeats: int) -> tuple[int, dict[str, dict[str, float]]]:
    """(cells, {seen-empty voxel setting: median milliseconds of a snapshot, of the surface the API's next_views
    reads (``FusedCloud.surface``), the occupancy grid, a suggestion of k = 1 and k = 3 views, and k = 1 with every
    candidate cast in full}) on the recording at 5 mm."""
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    out: dict[str, dict[str, float]] = {}
    cells = 0
    server = PlannerSettings().seen_voxel_cells
    for seen_cells, label in ((server, "a server's default"), (SEEN_VOXEL_CELLS, "the simulated station's")):
        cells, out[f"{seen_cells} cells ({seen_cells * 5} mm, {label})"] = time_one_setting(frames, seen_cells, repeats)
    return cells, out


def time_one_setting(frames: list[Any], seen_cells: int, repeats: int) -> tuple[int, dict[str, float]]:
    options = {**PlannerSettings().model_dump(), "seen_voxel_cells": seen_cells, "workspace": "free"}
    scan = ScanSession(voxel_size=0.005, seen_voxel_cells=seen_cells)
    while scan.cloud.cells < 1_000_000:
        for frame in frames:
            scan.add_frame(frame)
            if scan.cloud.cells >= 1_000_000:
                break
        else:
            break  # the recording holds fewer: report what there is
    snapshot = scan.snapshot()
    if scan.seen is None or scan.missed is None or scan.camera is None:
        raise SystemExit("the session has no seen-empty layers")
    seen, missed, view = scan.seen, scan.missed, scan.camera

    def grid() -> None:
        occupancy_grid(snapshot, seen_empty_keys=[seen.slots(), missed.slots()], seen_voxel_m=seen.voxel_size)

    def full() -> None:  # as plan_next_views, every candidate cast with every ray
        next_best_views(
            snapshot, seen_empty_keys=[seen.slots(), missed.slots()], seen_voxel_m=seen.voxel_size,
            camera=planner_camera(view, options), workspace=planner_workspace(options),
            observation_variance=observation_variance(view.noise, focal_px=float(view.K[0, 0])),
            current_pose=view.pose, taken_poses=scan.taken_views(), k=1, shortlist=None,
        )  # fmt: skip

    jobs: dict[str, Callable[[], object]] = {
        "snapshot": scan.snapshot,
        "surface": scan.cloud.surface,
        "grid": grid,
        "k1": lambda: plan_next_views(scan, snapshot, k=1, options=options),
        "k3": lambda: plan_next_views(scan, snapshot, k=3, options=options),
        "full": full,
    }
    row = {}
    for name, job in jobs.items():
        job()  # compile / warm
        seconds = []
        for _ in range(repeats):
            start = time.perf_counter()
            job()
            seconds.append(time.perf_counter() - start)
        row[name] = 1e3 * statistics.median(seconds)
    return scan.cloud.cells, row


def draw(curves: dict[tuple[str, str], list[list[float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SCENES), figsize=(14, 3.6), dpi=100)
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
