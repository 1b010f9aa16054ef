"""Benchmark of the fused cloud against Open3D's VoxelBlockGrid TSDF integration, side by side in one run.

    .venv/bin/python benchmarks/bench_fusion.py [--frames 20] [--repeats 3]

Same real frames for both (the shipped 7-Scenes recording: 640x480 Kinect, full resolution, no
decimation, recorded poses), same voxel sizes (1 cm and 5 mm):
- FusedCloud.integrate per frame (moments of every point into the voxel hash) and, separately, the refresh
  of C-bar_i / lambda_i / normals that a read triggers, per frame when refreshed after every frame;
- Open3D: compute_unique_block_coordinates + integrate per frame (TSDF and weight).
Then a cloud of >= 1M cells (5 mm cells, frames of the recording until there are a million): a 256x256
slice of both maps, a region query, and memory per cell. Prints Markdown for docs/BENCHMARKS.md; medians.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import statistics
import time
from collections.abc import Callable

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path

import fusion
from fusion.regions import low_confidence_regions
from ingest import DepthFrame, PointSet, frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path


def median_ms(values: list[float]) -> float:
    return 1e3 * statistics.median(values)


def timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def open3d_integration(frames: list[DepthFrame], voxel: float) -> list[float]:
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),  # type: ignore[arg-type]  # the stubs want SizeVectors; ints are taken
        voxel_size=voxel,
        block_resolution=16,
        block_count=100_000,
        device=device,
    )
    intrinsic = o3c.Tensor(frames[0].K, o3c.Dtype.Float64)  # type: ignore[call-overload]  # (Open3D's stubs)
    times = []
    for frame in frames:
        if frame.pose is None:
            raise SystemExit("bench_fusion: the shipped recording's frames have poses")
        depth = o3d.t.geometry.Image(o3c.Tensor(np.nan_to_num(frame.depth, posinf=0.0).astype(np.float32)))  # type: ignore[call-overload]
        extrinsic = o3c.Tensor(np.linalg.inv(frame.pose), o3c.Dtype.Float64)  # type: ignore[call-overload]

        def step(depth: object = depth, extrinsic: object = extrinsic) -> None:
            blocks = grid.compute_unique_block_coordinates(depth, intrinsic, extrinsic, depth_scale=1.0, depth_max=8.0)  # type: ignore[call-overload]
            grid.integrate(blocks, depth, intrinsic, extrinsic, depth_scale=1.0, depth_max=8.0)  # type: ignore[call-overload]

        times.append(timed(step))
    return times


def ours_integration(points: list[PointSet], voxel: float) -> tuple[list[float], list[float], fusion.FusedCloud]:
    cloud = fusion.FusedCloud(voxel)
    integrate_times, refresh_times = [], []
    for p in points:
        integrate_times.append(
            timed(functools.partial(cloud.integrate, p.points, p.covariances, viewpoint=p.viewpoint))
        )
        refresh_times.append(timed(cloud.refresh))
    return integrate_times, refresh_times, cloud


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    import open3d as o3d

    all_frames = [f for f in open_source("recording", path=sample_path(DEFAULT_RECORDING)) if isinstance(f, DepthFrame)]
    frames = all_frames[: args.frames]
    points = [frame_to_points(f, max_depth_m=8.0) for f in frames]
    # warm-up: numba compilation or cache load, Open3D's lazy initialisation
    ours_integration(points[:2], 0.01)
    open3d_integration(frames[:2], 0.01)
    lines = [
        f"Machine: {machine()}; open3d {o3d.__version__}; {datetime.date.today().isoformat()}. "
        f"{len(frames)} real 640x480 frames ({int(np.mean([len(p) for p in points]))} points each), "
        f"medians over frames 3.. of {args.repeats} runs.",
        "",
        "| voxel | scanfuse integrate | Open3D VoxelBlockGrid integrate | ratio (Open3D time / ours) "
        "| frames/s (ours) | scanfuse refresh per frame | integrate + refresh every frame | bytes per cell |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for voxel in (0.01, 0.005):
        ours, refresh, theirs = [], [], []
        cloud = None
        for _ in range(args.repeats):
            integrate_times, refresh_times, cloud = ours_integration(points, voxel)
            ours.append(median_ms(integrate_times[3:]))
            refresh.append(median_ms(refresh_times[3:]))
            theirs.append(median_ms(open3d_integration(frames, voxel)[3:]))
        o, r, t = statistics.median(ours), statistics.median(refresh), statistics.median(theirs)
        assert cloud is not None
        lines.append(
            f"| {voxel * 1e3:.0f} mm | {o:.1f} ms | {t:.1f} ms | {t / o:.2f} | {1e3 / o:.0f} | {r:.1f} ms | "
            f"{o + r:.1f} ms | {cloud.nbytes / cloud.cells:.0f} ({cloud.cells} cells) |"
        )

    # >= 1M cells: frames of the recording at 5 mm until the cloud holds a million
    big = fusion.FusedCloud(0.005)
    for frame in all_frames:
        p = frame_to_points(frame, max_depth_m=8.0)
        big.integrate(p.points, p.covariances, viewpoint=p.viewpoint)
        if big.cells >= 1_000_000:
            break
    snapshot_time = timed(big.snapshot)
    snap = big.snapshot()
    centre = np.median(snap.positions[: len(snap) // 2], axis=0)

    def slice_maps() -> None:
        fusion.cloud_maps_on_plane(snap, origin=centre, normal=[0, 0, 1], extent=1.0, resolution=256)

    slice_times = [timed(slice_maps) for _ in range(max(3, args.repeats))]
    lines += [
        "",
        f"Cloud of {len(snap):,} cells (5 mm): snapshot {snapshot_time * 1e3:.0f} ms (refresh of all pending "
        f"cells included); 256x256 slice of both maps (1 m square through the kitchen) "
        f"{median_ms(slice_times):.0f} ms (target <= 100 ms); {big.nbytes / big.cells:.0f} bytes per cell "
        "(target <= 200, capacity included).",
    ]
    region_times = [timed(lambda: low_confidence_regions(snap)) for _ in range(max(3, args.repeats))]
    regions = low_confidence_regions(snap)
    lines.append(f"Region query on it: {median_ms(region_times):.0f} ms, {len(regions)} regions (target <= 100 ms).")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
