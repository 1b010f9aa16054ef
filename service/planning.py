"""Next views of a scan session: ``fusion.next_best_views`` for the session's camera, its noise model and the
station's workspace (``PlannerSettings``). The API's ``next_views``, ``scanfuse simulate`` and the benchmark
all plan through here."""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from fusion import CloudSnapshot
from fusion.next_views import Camera, NextView, ObservationVariance, Workspace, next_best_views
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
    snapshot: CloudSnapshot,
    *,
    k: int,
    options: dict[str, Any],
    objective: Literal["information", "unobserved"] = "information",
) -> list[NextView]:
    """The ``k`` best next views of ``scan`` (its cloud as ``snapshot``), best first. ``options``: the fields of
    ``PlannerSettings``. Raises NoViewYet before a posed depth frame was fused, ValueError for bad options."""
    view = scan.camera
    if view is None or scan.seen is None or scan.missed is None or len(snapshot) == 0:
        raise NoViewYet("no depth frame has been fused yet: the next views are planned for its camera")
    seen = np.concatenate([scan.seen.keys(), scan.missed.keys()])
    return next_best_views(
        snapshot,
        seen_empty_keys=seen,
        seen_voxel_m=scan.seen.voxel_size,
        camera=planner_camera(view, options),
        observation_variance=observation_variance(view.noise, focal_px=float(view.K[0, 0])),
        workspace=planner_workspace(options),
        current_pose=view.pose,
        k=k,
        objective=objective,
        travel_per_m=float(options.get("travel_per_m", 0.25)),
    )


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
