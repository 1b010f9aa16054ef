"""A simulated scanning station: a virtual depth camera (``ingest.sources.simulated``) around a mesh, moved by a
strategy after each frame, with the surface coverage after each view.

Strategies: ``next-views`` (the planner's best view, ``service.planning``), ``unobserved`` (the same planner
scoring views by the unobserved voxels they see, Isler et al. 2016), ``regions`` (the first low-confidence
region's suggested view: its centroid plus the standoff along its normal) and ``random`` (a uniformly random
position of the workspace, looking at the object's centre). Coverage is the share of area-uniform samples of the
object's surface within ``COVERAGE_TOLERANCE_VOXELS`` cells of a fused cell.

Two drivers: ``simulate_in_process`` fuses in a ``ScanSession`` of this process (the benchmark); ``scanfuse
simulate`` (``service.cli.simulate``) closes the same loop through a real server over HTTP.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from fusion import low_confidence_regions
from fusion.next_views import look_at
from ingest.frames import DepthFrame
from ingest.sources.simulated import MeshScene, SimulatedCamera
from service.pipeline import ScanSession
from service.planning import plan_next_views
from service.settings import PlannerSettings

STRATEGIES = ("next-views", "unobserved", "regions", "random")
COVERAGE_TOLERANCE_VOXELS = 1.5
COVERAGE_SAMPLES = 20_000
FIRST_VIEW_ELEVATION_DEG = 30.0
MIN_RANDOM_ELEVATION_DEG = 6.0  # a hemisphere's random views stay this far above its rim

SEEN_VOXEL_CELLS = 2  # an object on a station: seen-empty voxels of 2 cells (a server's default is 4, for rooms)
RADIUS_PER_SIZE = 2.3  # the workspace's default radius, in object sizes (the bunny: 0.36 m)

FloatArray = NDArray[np.float64]


def default_radius(scene: MeshScene) -> float:
    """The workspace radius for an object: ``RADIUS_PER_SIZE`` times its largest extent."""
    corners = scene.vertices[np.unique(scene.triangles[: scene.object_triangles])]
    return RADIUS_PER_SIZE * float(np.ptp(corners, axis=0).max())


@dataclass
class Station:
    """The station's geometry: the camera (its scene), the workspace's shape and radius around the object's
    centre, and the coverage samples of the object's surface."""

    camera: SimulatedCamera
    workspace: str = "sphere"
    radius_m: float = 0.35
    seed: int = 0
    samples: FloatArray = field(init=False)
    _rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.camera.scene, MeshScene):
            raise ValueError("the simulated station's camera must render a MeshScene (its coverage samples the mesh)")
        if self.workspace not in ("sphere", "hemisphere"):
            raise ValueError(f"the simulated station moves on a sphere or hemisphere, not {self.workspace!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"radius_m must be > 0, got {self.radius_m}")
        self.samples = self.scene.surface_samples(COVERAGE_SAMPLES, seed=self.seed)
        self._rng = np.random.default_rng(self.seed)

    @property
    def scene(self) -> MeshScene:
        return cast(MeshScene, self.camera.scene)  # checked in __post_init__

    @property
    def center(self) -> FloatArray:
        return np.asarray(self.scene.center, dtype=np.float64)

    @property
    def object_radius_m(self) -> float:
        """The object's farthest vertex from its centre."""
        corners = self.scene.vertices[np.unique(self.scene.triangles[: self.scene.object_triangles])]
        return float(np.linalg.norm(corners - self.center, axis=1).max())

    def first_pose(self) -> FloatArray:
        elevation = math.radians(FIRST_VIEW_ELEVATION_DEG)
        return look_at(self.center + self.radius_m * np.array([math.cos(elevation), 0.0, math.sin(elevation)]),
                       self.center)  # fmt: skip

    def random_pose(self) -> FloatArray:
        low = math.sin(math.radians(MIN_RANDOM_ELEVATION_DEG))
        while True:
            direction = self._rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            if self.workspace == "sphere" or direction[2] >= low:
                return look_at(self.center + self.radius_m * direction, self.center)

    def coverage(self, positions: FloatArray, *, voxel_size: float) -> float:
        """Share of the surface samples within ``COVERAGE_TOLERANCE_VOXELS`` cells of a fused cell."""
        if len(positions) == 0:
            return 0.0
        distance, _ = cKDTree(positions).query(
            self.samples, distance_upper_bound=COVERAGE_TOLERANCE_VOXELS * voxel_size
        )
        return float(np.mean(np.isfinite(distance)))

    def planner_options(self) -> dict[str, Any]:
        """The planner's settings for this station (``PlannerSettings`` fields): its workspace, the object's
        centre and reach, the camera's range, ``SEEN_VOXEL_CELLS``; no travel cost (every view of a simulated
        station costs the same)."""
        return {
            "workspace": self.workspace,
            "radius_m": self.radius_m,
            "center": tuple(self.center),
            "object_radius_m": self.object_radius_m,
            "min_range_m": self.camera.min_depth_m,
            "max_range_m": max(self.camera.max_depth_m, self.radius_m * 1.5),
            "travel_per_m": 0.0,
            "seen_voxel_cells": SEEN_VOXEL_CELLS,
        }


def region_pose(views: list[tuple[Any, Any]]) -> FloatArray | None:
    """The pose of the first regions' suggested view, (position, target) pairs best first; None without one."""
    for position, target in views:
        eye, aim = np.asarray(position, dtype=np.float64), np.asarray(target, dtype=np.float64)
        if np.linalg.norm(eye - aim) > 0:
            return look_at(eye, aim)
    return None


@dataclass
class Step:
    """One view of a simulated scan: its number (from 1), the coverage after it, the fused cells, and how long
    choosing the next view took (seconds)."""

    view: int
    coverage: float
    cells: int
    plan_s: float


def run_loop(
    station: Station,
    *,
    strategy: str,
    views: int,
    push: Callable[[DepthFrame], tuple[FloatArray, float]],
    next_pose: Callable[[str], FloatArray | None],
    goal: float | None = None,
    on_step: Callable[[Step], None] | None = None,
) -> list[Step]:
    """Take up to ``views`` views: render, ``push`` (-> fused cell positions, voxel size), measure the coverage,
    then move where ``strategy`` says (``next_pose(strategy)``; random when it has nothing). Stops early once
    the coverage reaches ``goal``."""
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; known: {', '.join(STRATEGIES)}")
    pose = station.first_pose()
    steps: list[Step] = []
    for view in range(views):
        positions, voxel = push(station.camera.frame(pose, seq=view, timestamp=float(view)))
        coverage = station.coverage(positions, voxel_size=voxel)
        start = time.perf_counter()
        if (goal is None or coverage < goal) and view + 1 < views:
            chosen = station.random_pose() if strategy == "random" else next_pose(strategy)
            pose = station.random_pose() if chosen is None else chosen
        steps.append(Step(view + 1, coverage, len(positions), time.perf_counter() - start))
        if on_step is not None:
            on_step(steps[-1])
        if goal is not None and coverage >= goal:
            break
    return steps


def simulate_in_process(
    station: Station,
    *,
    strategy: str,
    views: int,
    voxel_size: float,
    goal: float | None = None,
    region_options: dict[str, Any] | None = None,
    planner_options: dict[str, Any] | None = None,
) -> list[Step]:
    """``run_loop`` with fusion in a ``ScanSession`` of this process (as a server's session fuses: fidelity on,
    the seen-empty layer at the planner's default resolution)."""
    options = {**PlannerSettings().model_dump(), **station.planner_options(), **(planner_options or {})}
    scan = ScanSession(voxel_size=voxel_size, seen_voxel_cells=int(options["seen_voxel_cells"]),
                       no_return_range_m=float(options["no_return_range_m"]))  # fmt: skip

    def push(frame: DepthFrame) -> tuple[FloatArray, float]:
        scan.add_frame(frame)  # a view of nothing (every ray missed) fuses nothing: the view is spent all the same
        return scan.cloud.cell_means()[0], voxel_size

    def next_pose(name: str) -> FloatArray | None:
        snapshot = scan.snapshot()
        if name == "regions":
            found = low_confidence_regions(snapshot, **{"standoff_m": station.radius_m, **(region_options or {})})
            return region_pose([(r.next_view_position, r.next_view_target) for r in found])
        objective: Literal["information", "unobserved"] = "unobserved" if name == "unobserved" else "information"
        chosen = plan_next_views(scan, snapshot, k=1, options=options, objective=objective)
        return chosen[0].pose if chosen else None

    return run_loop(station, strategy=strategy, views=views, push=push, next_pose=next_pose, goal=goal)


def views_to_goal(steps: list[Step], goal: float) -> int | None:
    """The number of views after which the coverage first reached ``goal`` (None: never)."""
    for step in steps:
        if step.coverage >= goal:
            return step.view
    return None
