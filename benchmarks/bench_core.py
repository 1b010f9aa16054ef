"""Benchmark of the uncertainty core against Open3D, side by side in one run, on real 7-Scenes frames.

    .venv/bin/python benchmarks/bench_core.py [--repeats 5] [--shared ../shared/data]

Times fusion.analyze against Open3D's PointCloud.estimate_covariances (kNN 30) on the same points (run
alternately, so that a change of load hits both), the literal O(N^2) reference at small N, and both maps
on a 256x256 plane slice of a 1M-point cloud. --heading names the printed section.
Prints a Markdown report (medians of the repeats) for docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path
from numpy.typing import NDArray

import fusion
from fusion.reference import reference_covariances
from ingest import frame_to_points, open_source

FloatArray = NDArray[np.float64]
ROOT = Path(__file__).resolve().parents[1]
SCENE = "7scenes-redkitchen-subset"


def load_frame_points(folder: Path, index: int) -> FloatArray:
    """World-frame points of one 7-Scenes frame, through the dataset adapter (pixels 0 and 65535 dropped)."""
    for frame in open_source("dataset", path=folder):
        if frame.seq == index:
            return frame_to_points(frame).points
    raise SystemExit(f"bench_core: no frame {index} in {folder}")


def median_time(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def paired_median_times(first: Callable[[], object], second: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median times of two functions run alternately, so that a change of load hits both alike."""
    a, b = [], []
    for _ in range(repeats):
        a.append(median_time(first, 1))
        b.append(median_time(second, 1))
    return statistics.median(a), statistics.median(b)


def open3d_covariances(points: FloatArray) -> None:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(30))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--heading", default="Uncertainty core (issue 2)", help="title of the printed section")
    args = parser.parse_args()
    load_before = os.getloadavg()
    folder = args.shared / SCENE
    if not folder.is_dir():
        raise SystemExit(f"bench_core: needs the real 7-Scenes frames at {folder} (../shared/data)")
    import open3d as o3d

    frames = sorted(int(p.name[6:12]) for p in folder.glob("frame-*.depth.png"))
    pool = np.vstack([load_frame_points(folder, i) for i in frames[::10][:5]])
    rng = np.random.default_rng(0)
    fusion.analyze(pool[:5000])  # loads the compiled kernels (numba's cache) before any timing
    rows = []
    per_point = {}
    for n in (10_000, 100_000, 256_000, 1_000_000):
        pts = pool[np.sort(rng.choice(len(pool), n, replace=False))] if n < len(pool) else pool[:n]
        reps = args.repeats if n <= 256_000 else max(3, args.repeats // 2)
        ours, theirs = paired_median_times(
            functools.partial(fusion.analyze, pts), functools.partial(open3d_covariances, pts), reps
        )
        per_point[n] = ours / n
        rows.append(f"| {n:,} | {ours:.3f} | {theirs:.3f} | {ours / theirs:.2f} | {1e6 * ours / n:.2f} |")
    small = pool[rng.choice(len(pool), 2000, replace=False)]
    literal = median_time(lambda: reference_covariances(small, scale=1.0, k=8), 3)
    fast_small = median_time(lambda: fusion.analyze(small), args.repeats)

    cloud = pool[:1_000_000]
    fits = fusion.analyze(cloud)
    centre = np.median(cloud, axis=0)
    slice_kw = {"origin": centre, "normal": [1.0, 0.0, 0.0], "extent": 2.0, "resolution": 256}
    maps_time = median_time(lambda: fusion.maps_on_plane(fits, **slice_kw), args.repeats)  # type: ignore[arg-type]
    sample = fusion.maps_on_plane(fits, **slice_kw)  # type: ignore[arg-type]
    lik_only = median_time(lambda: fusion.likelihood_map(fits, sample.points.reshape(-1, 3)), args.repeats)
    bytes_per_point = fits.nbytes / fits.count
    omega = np.broadcast_to(np.eye(3) * 1e-6, (fits.count, 3, 3))
    noisy_bytes = fusion.analyze(cloud[:100_000], covariances=omega[:100_000]).nbytes / 100_000

    growth = per_point[1_000_000] / per_point[100_000]
    load_after = os.getloadavg()
    print(f"## {args.heading} — {datetime.date.today().isoformat()}\n")
    print(f"Machine: {machine()}; Open3D {o3d.__version__}. Medians of {args.repeats} runs (3 at 1M).")
    print(f"Load average (1 min) at start {load_before[0]:.2f}, at end {load_after[0]:.2f}.")
    print(f"Data: real 7-Scenes RedKitchen frames {frames[::10][:5]} back-projected to world frame, random subsets.\n")
    print("| points | fusion.analyze (s) | Open3D estimate_covariances kNN30 (s) | ratio ours/Open3D | us per point |")
    print("| --- | --- | --- | --- | --- |")
    print("\n".join(rows))
    print(
        f"\nLiteral O(N^2) reference on 2,000 points: {literal:.3f} s vs fast path {fast_small:.4f} s "
        f"({literal / fast_small:.0f}x)."
    )
    print(
        f"Both maps on a 256x256 slice of the 1M-point cloud: {1000 * maps_time:.0f} ms "
        f"(likelihood alone {1000 * lik_only:.0f} ms); slice non-zero pixels: "
        f"{int((sample.likelihood > 0).sum())}."
    )
    print(f"Time per point, 1e6 vs 1e5 points: x{growth:.2f}.")
    print(f"LocalFits memory: {bytes_per_point:.0f} bytes/point (noise-free), {noisy_bytes:.0f} with covariances.")


if __name__ == "__main__":
    main()
