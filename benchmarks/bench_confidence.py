"""Which kernel sigma lets the fused confidence tell good surfaces from bad ones, on the shipped recording.

    .venv/bin/python benchmarks/bench_confidence.py [--voxel 0.01] [--sigmas 0.75,1,1.5,2] [--image docs/images/x.png]

The shipped recording (45 real 640x480 RedKitchen Kinect frames with their poses) is fused at 1 cm cells for
each kernel sigma (in cells). Four kinds of cell, from the frames that saw them (each frame's points binned
into the same cells):
- well seen: seen by at least 10 frames, within 60 degrees of the cell's normal by at least one;
- seen once: seen by one frame only;
- grazing: seen only at more than 75 degrees from the cell's normal;
- frontal: seen within 30 degrees of the cell's normal by some frame;
- out of register: frame 22 fused a second time, in register and moved by 5 mm and 1 cm along its optical axis
  (what a misregistered frame leaves): the drop of the median confidence of the cells it touches.
For each sigma the median confidence of each kind; the default is the smallest sigma (a refresh costs about
sigma^3) at which well-seen cells are surer than cells seen once and than grazing ones, and the 1 cm drop is
positive. Also the time a full refresh takes, and one frame's integrate + refresh.
Prints Markdown for docs/BENCHMARKS.md; ``--image`` draws the kitchen coloured by the confidence at the chosen
sigma.
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path

import fusion
from ingest import DepthFrame, PointSet, frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path


def cell_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    v = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    return np.asarray((v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2])


def frames_per_cell(point_sets: list[PointSet], voxel: float) -> dict[str, np.ndarray]:
    """Per cell key: how many frames saw it, and the largest cosine between a viewing ray and ... (filled later)."""
    keys = [np.unique(cell_keys(p.points, voxel)) for p in point_sets]
    every = np.concatenate(keys)
    unique, counts = np.unique(every, return_counts=True)
    return {"keys": unique, "frames": counts, "per_frame": keys}  # type: ignore[dict-item]


def best_view_cosine(
    snapshot: fusion.CloudSnapshot, point_sets: list[PointSet], seen: dict[str, Any], voxel: float
) -> np.ndarray:
    """Per snapshot cell, the largest |cos| between its normal and the direction to a camera that saw it."""
    best = np.zeros(len(snapshot))
    order = np.argsort(snapshot.keys)
    sorted_keys = snapshot.keys[order]
    for p, keys in zip(point_sets, seen["per_frame"], strict=True):
        rows = order[np.searchsorted(sorted_keys, keys)]
        ray = p.viewpoint[None, :] - snapshot.positions[rows]
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        cos = np.abs(np.einsum("ij,ij->i", ray, snapshot.normals[rows].astype(np.float64)))
        best[rows] = np.maximum(best[rows], cos)
    return best


def fuse(point_sets: list[PointSet], voxel: float, sigma: float) -> tuple[fusion.FusedCloud, float]:
    cloud = fusion.FusedCloud(voxel, kernel_sigma_m=sigma)
    for p in point_sets:
        cloud.integrate(p.points, p.covariances, viewpoint=p.viewpoint)
    start = time.perf_counter()
    cloud.refresh()
    return cloud, time.perf_counter() - start


def shifted(p: object, metres: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points, viewpoint = p.points, p.viewpoint  # type: ignore[attr-defined]
    axis = points.mean(axis=0) - viewpoint
    axis /= np.linalg.norm(axis)
    return points + metres * axis, p.covariances, viewpoint  # type: ignore[attr-defined]


def measure(point_sets: list[PointSet], voxel: float, scale: float) -> dict[str, float]:
    sigma = scale * voxel
    cloud, refresh_s = fuse(point_sets, voxel, sigma)
    snapshot = cloud.snapshot()
    seen = frames_per_cell(point_sets, voxel)
    frames = np.zeros(len(snapshot), np.int64)
    order = np.argsort(snapshot.keys)
    frames[order[np.searchsorted(snapshot.keys[order], seen["keys"])]] = seen["frames"]
    cosine = best_view_cosine(snapshot, point_sets, seen, voxel)
    confidence = snapshot.confidence
    well = (frames >= 10) & (cosine >= np.cos(np.radians(60)))
    once = frames == 1
    grazing = (cosine < np.cos(np.radians(75))) & (frames >= 1)
    drops = {}
    for metres in (0.0, 0.005, 0.01):  # frame 22 fused once more: in register, then 5 mm and 1 cm off
        again, _ = fuse(point_sets, voxel, sigma)
        moved = shifted(point_sets[22], metres)
        start = time.perf_counter()
        again.integrate(moved[0], moved[1], viewpoint=moved[2])
        again.refresh()
        frame_s = time.perf_counter() - start
        after = again.snapshot()
        touched = np.isin(after.keys, np.unique(cell_keys(moved[0], voxel)))
        drops[metres] = float(np.median(after.confidence[touched]))
    result = {
        "scale": scale,
        "cells": float(len(snapshot)),
        "well": float(np.median(confidence[well])),
        "once": float(np.median(confidence[once])),
        "grazing": float(np.median(confidence[grazing])),
        "frontal": float(np.median(confidence[cosine >= np.cos(np.radians(30))])),
        "drop5": drops[0.0] - drops[0.005],
        "drop10": drops[0.0] - drops[0.01],
        "refresh_s": refresh_s,
        "frame_s": frame_s,
        "n_well": float(well.sum()),
        "n_once": float(once.sum()),
        "n_grazing": float(grazing.sum()),
    }
    result["separation"] = min(result["well"] - result["once"], result["well"] - result["grazing"], result["drop10"])
    return result


def draw(point_sets: list[PointSet], voxel: float, sigma: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cloud, _ = fuse(point_sets, voxel, sigma)
    snapshot = cloud.snapshot()
    # the first camera's view: project the cells into frame 0's image
    pose = open_source("recording", path=sample_path(DEFAULT_RECORDING))
    first = next(iter(pose))
    if not isinstance(first, DepthFrame) or first.pose is None:
        raise SystemExit("bench_confidence: the shipped recording's frames are depth frames with poses")
    world_to_camera = np.linalg.inv(first.pose)
    camera = snapshot.positions @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    front = camera[:, 2] > 0.1
    uv = camera[front, :2] / camera[front, 2:3] * first.K[0, 0] + first.K[:2, 2]
    order = np.argsort(-camera[front, 2])  # far first: near cells drawn over them
    figure, axis = plt.subplots(figsize=(8, 6), dpi=100)
    points = axis.scatter(
        uv[order, 0], uv[order, 1], c=snapshot.confidence[front][order], s=2, cmap="viridis", vmin=0, vmax=1
    )
    axis.set_xlim(0, first.depth.shape[1])
    axis.set_ylim(first.depth.shape[0], 0)
    axis.set_aspect("equal")
    axis.set_axis_off()
    figure.colorbar(points, ax=axis, label="cell confidence 1 - 3 lambda (higher = surer)")
    axis.set_title(f"shipped recording, {len(snapshot)} cells of {voxel * 100:g} cm, kernel sigma {sigma * 100:g} cm")
    figure.savefig(path, bbox_inches="tight")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--voxel", type=float, default=0.01)
    parser.add_argument("--sigmas", default="0.75,1,1.5,2")
    parser.add_argument("--image", type=Path, default=None)
    args = parser.parse_args()
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    point_sets = [frame_to_points(f, max_depth_m=4.0) for f in frames]
    fuse(point_sets[:1], args.voxel, args.voxel)  # compile
    rows = [measure(point_sets, args.voxel, float(s)) for s in args.sigmas.split(",")]
    # the smallest sigma that separates all three (a refresh costs about sigma^3): else the best separating one
    separating = [r for r in rows if r["separation"] > 0]
    best = min(separating, key=lambda r: r["scale"]) if separating else max(rows, key=lambda r: r["separation"])
    print(f"## Fused confidence and the kernel sigma (issue 16) — {datetime.date.today()}\n")
    print(f"`benchmarks/bench_confidence.py`. Machine: {machine()}. The shipped recording's {len(frames)} frames")
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"(max depth 4 m) at {args.voxel * 100:g} cm cells; medians of the cells' confidence 1 - 3 lambda. Load")
    print(f"average at the start {load} (a shared machine: the times are indicative).\n")
    print("| sigma (cells) | cells | well seen | seen once | frontal (< 30 deg) | grazing (> 75 deg) | frame 22 again: "
          "drop 5 mm off | drop 1 cm off | smallest of well - once, well - grazing, drop 1 cm | full refresh (s) | "
          "one frame + its refresh (s) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['scale']:g} | {r['cells']:.0f} | {r['well']:.3f} | {r['once']:.3f} | {r['frontal']:.3f} | "
            f"{r['grazing']:.3f} | {r['drop5']:.3f} | {r['drop10']:.3f} | {r['separation']:.3f} | "
            f"{r['refresh_s']:.2f} | {r['frame_s']:.2f} |"
        )
    print(
        f"\nCells: {best['n_well']:.0f} well seen, {best['n_once']:.0f} seen once, {best['n_grazing']:.0f} grazing. "
        f"Smallest sigma separating all three: {best['scale']:g} cells (the image below)."
    )
    if args.image is not None:
        draw(point_sets, args.voxel, best["scale"] * args.voxel, args.image)
        shown = args.image.relative_to("docs") if args.image.is_relative_to("docs") else args.image
        print(f"\n![kitchen coloured by confidence]({shown})")


if __name__ == "__main__":
    main()
