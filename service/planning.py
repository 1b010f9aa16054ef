"""Next views of a scan session: ``fusion.next_best_views`` for the session's camera, its noise model and the
station's workspace (``PlannerSettings``). The API's ``next_views``, ``scanfuse simulate`` and the benchmark
all plan through here."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from fusion import CloudSnapshot, Region, SurfaceView
from fusion.next_views import (
    Camera,
    NextView,
    ObservationVariance,
    OccupancyGrid,
    Workspace,
    best_view_of_each,
    look_at,
    next_best_views,
    occupancy_grid,
)
from service.pipeline import CameraView, ScanSession


class NoViewYet(RuntimeError):
    """No depth frame with a known pose was fused yet: there is no camera to plan for."""


def observation_variance(noise: Any, *, focal_px: float) -> ObservationVariance:
    """sigma_n^2(range, incidence) of a noise model (``ingest.noise``): its depth and lateral sigmas at that range
    (taken as the depth) and incidence, projected on the surface normal."""

    def variance(ranges: NDArray[np.float64], incidence: NDArray[np.float64]) -> NDArray[np.float64]:
        lateral, axial = noise.sigmas(depth=ranges, incidence=incidence, focal_px=focal_px)
        return np.asarray(axial**2 * np.cos(incidence) ** 2 + lateral**2 * np.sin(incidence) ** 2)

    return variance


def planner_camera(view: CameraView, options: dict[str, Any]) -> Camera:
    return Camera(
        K=np.asarray(view.K, dtype=np.float64),
        width=view.width,
        height=view.height,
        min_range_m=float(options.get("min_range_m", 0.2)),
        max_range_m=float(options.get("max_range_m", 2.0)),
        max_incidence_deg=float(options.get("max_incidence_deg", 75.0)),
    )


def planner_workspace(options: dict[str, Any]) -> Workspace:
    center = options.get("center")
    return Workspace(
        shape=options.get("workspace", "sphere"),
        center=None if center is None else (float(center[0]), float(center[1]), float(center[2])),
        radius_m=options.get("radius_m"),
        object_radius_m=options.get("object_radius_m"),
        up=tuple(float(v) for v in options.get("up", (0.0, 0.0, 1.0))),  # type: ignore[arg-type]
        positions=int(options.get("positions", 96)),
    )


def plan_next_views(
    scan: ScanSession,
    snapshot: CloudSnapshot | SurfaceView,
    *,
    k: int,
    options: dict[str, Any],
    objective: Literal["information", "unobserved"] = "information",
    grid: OccupancyGrid | None = None,
) -> list[NextView]:
    """The ``k`` best next views of ``scan`` (its cloud as ``snapshot``, or its ``FusedCloud.surface``), best first,
    the views it has taken already expected to reveal nothing new. ``options``: the fields of ``PlannerSettings``;
    grid: ``shared_grid``'s for this snapshot (None: built here). Raises NoViewYet before a posed depth frame was
    fused, ValueError for bad options."""
    view = scan.camera
    if view is None or scan.seen is None or scan.missed is None or len(snapshot) == 0:
        raise NoViewYet("no depth frame has been fused yet: the next views are planned for its camera")
    return next_best_views(
        snapshot,
        seen_empty_keys=[scan.seen.slots(), scan.missed.slots()],
        seen_voxel_m=scan.seen.voxel_size,
        camera=planner_camera(view, options),
        observation_variance=observation_variance(view.noise, focal_px=float(view.K[0, 0])),
        workspace=planner_workspace(options),
        current_pose=view.pose,
        taken_poses=scan.taken_views(),
        k=k,
        objective=objective,
        travel_per_m=float(options.get("travel_per_m", 0.25)),
        grid=grid,
    )


def shared_grid(
    scan: ScanSession, snapshot: CloudSnapshot | SurfaceView, options: dict[str, Any]
) -> OccupancyGrid | None:
    """The occupancy grid that ``plan_next_views`` and ``region_views`` would each build for this snapshot, built
    once for both (a live cycle asks for both); None when there is nothing to plan for yet, or when the workspace
    sets a centre or an object radius (the regions' views are planned without them, so their grids differ)."""
    if scan.camera is None or scan.seen is None or scan.missed is None or len(snapshot) == 0:
        return None
    if options.get("center") is not None or options.get("object_radius_m") is not None:
        return None
    return occupancy_grid(
        snapshot, seen_empty_keys=[scan.seen.slots(), scan.missed.slots()], seen_voxel_m=scan.seen.voxel_size
    )


REGION_VIEWS = 8  # regions (best first) whose suggested view the planner chooses
REGION_VIEW_TILT_DEG = 30.0  # candidate views of a region: along its normal and six tilted this far from it


def region_views(scan: ScanSession, snapshot: CloudSnapshot, regions: list[Region], *, options: dict[str, Any],
                 standoff_m: float, grid: OccupancyGrid | None = None) -> list[Region]:  # fmt: skip
    """``regions`` with the suggested views of the first ``REGION_VIEWS`` chosen by the planner: of the views
    ``standoff_m`` (within the sensor's range) from each region's centroid, along its normal or tilted
    ``REGION_VIEW_TILT_DEG`` from it, looking at the centroid, the one expected to bring the most (the region's own
    heuristic view is among them). Unchanged before a depth frame was fused. grid: ``shared_grid``'s."""
    view = scan.camera
    if view is None or scan.seen is None or scan.missed is None or not regions or len(snapshot) == 0:
        return regions
    camera = planner_camera(view, options)
    distance = min(max(standoff_m, camera.min_range_m * 1.05), camera.max_range_m)
    up = np.asarray(options.get("up", (0.0, 0.0, 1.0)), dtype=np.float64)
    poses, groups = [], []
    for index, region in enumerate(regions[:REGION_VIEWS]):
        for direction in _cone(np.asarray(region.normal, dtype=np.float64), math.radians(REGION_VIEW_TILT_DEG)):
            try:
                poses.append(look_at(region.centroid + distance * direction, region.centroid, up))
            except ValueError:  # eye and target coincide: not a view
                continue
            groups.append(index)
    if not poses:
        return regions
    try:
        best = best_view_of_each(
            snapshot, seen_empty_keys=[scan.seen.slots(), scan.missed.slots()],
            seen_voxel_m=scan.seen.voxel_size, camera=camera,
            observation_variance=observation_variance(view.noise, focal_px=float(view.K[0, 0])),
            candidates=np.asarray(poses), groups=groups, current_pose=view.pose,
            travel_per_m=float(options.get("travel_per_m", 0.25)), grid=grid,
        )  # fmt: skip
    except ValueError:  # e.g. every candidate inside the surface: keep the heuristic views
        return regions
    out = list(regions)
    for index, chosen in best.items():
        region = regions[index]
        out[index] = dataclasses.replace(region, next_view_position=chosen.position, next_view_target=region.centroid)
    return out


def _cone(axis: NDArray[np.float64], tilt: float) -> list[NDArray[np.float64]]:
    """The unit ``axis`` and six unit directions ``tilt`` radians from it, evenly around it."""
    axis = axis / np.linalg.norm(axis)
    side = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    third = np.cross(axis, side)
    return [axis] + [
        math.cos(tilt) * axis + math.sin(tilt) * (math.cos(a) * side + math.sin(a) * third)
        for a in np.arange(6) * math.pi / 3
    ]


def view_to_dict(view: NextView) -> dict[str, Any]:
    """A next view as JSON-ready data: pose as 16 numbers, row-major camera-to-world (OpenCV camera axes)."""

    def vec(values: Any) -> list[float]:
        return [round(float(v), 6) for v in values]

    return {
        "pose": [round(float(v), 9) for v in np.asarray(view.pose).ravel()],
        "position": vec(view.position),
        "target": vec(view.target),
        "gain": round(view.gain, 4) if math.isfinite(view.gain) else 0.0,
        "gain_components": {name: round(value, 4) for name, value in view.components.items()},
        "visible_cells": view.visible_cells,
    }
