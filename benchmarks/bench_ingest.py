"""Benchmark of ingest: depth -> points + covariances, and recording decode rate, with Open3D side by side.

    .venv/bin/python benchmarks/bench_ingest.py [--repeats 15]

- Back-projection of 640x400 and 1280x800 stereo frames (OAK resolutions) into world points with ray-aligned
  covariances, single-threaded (our numba kernel is serial; Open3D gets OMP_NUM_THREADS=1), against Open3D's
  PointCloud.create_from_depth_image, which makes points only (no covariances) from the same depth.
- Decode rate of the shipped recording (45 real 640x480 frames through RecordingReader, as fast as possible)
  in frames per second and as a multiple of real time at 30 fps.
Prints a Markdown report with medians of the repeats for docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
from _machine import machine  # run as a script: benchmarks/ is on sys.path

from ingest import DepthFrame, StereoNoise, frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path


def times(fn: Callable[[], object], repeats: int) -> list[float]:
    fn()  # warm-up: numba compilation or cache load, ray-grid cache, Open3D's lazy init
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


def stereo_frame(width: int, height: int, rng: np.random.Generator) -> DepthFrame:
    """A frame like an OAK's: 0.4-4 m depth with 8 % holes, fx = 0.8 * width, a rotated pose."""
    depth = rng.uniform(0.4, 4.0, (height, width)).astype(np.float32)
    depth[rng.random((height, width)) < 0.08] = 0.0
    K = np.array([[0.8 * width, 0, width / 2], [0, 0.8 * width, height / 2], [0, 0, 1.0]])
    angle = 0.3
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    pose[:3, 3] = [0.2, -0.1, 1.0]
    noise = StereoNoise.from_stereo_settings(baseline_m=0.075, subpixel=True, fractional_bits=5)
    return DepthFrame(depth=depth, K=K, pose=pose, timestamp=0.0, seq=0, sensor_id="bench", noise=noise)


def open3d_points(frame: DepthFrame) -> Callable[[], object]:
    import open3d as o3d

    height, width = frame.shape
    K = frame.K
    intrinsic = o3d.camera.PinholeCameraIntrinsic(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    if frame.pose is None:
        raise SystemExit("bench_ingest: the shipped recording's frames have poses")
    image = o3d.geometry.Image(np.ascontiguousarray(frame.depth))  # type: ignore[call-overload]  # float32 is taken
    extrinsic = np.linalg.inv(frame.pose)  # Open3D takes world -> camera
    return lambda: o3d.geometry.PointCloud.create_from_depth_image(
        image, intrinsic, extrinsic, depth_scale=1.0, depth_trunc=1000.0
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # before Open3D loads its OpenMP runtime: one core each
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    rng = np.random.default_rng(0)
    lines = [
        f"Machine: {machine()}; open3d {o3d.__version__}; {datetime.date.today().isoformat()}; "
        f"medians of {args.repeats} runs, one thread.",
        "",
        "| frame | points | scanfuse points + covariances | Open3D points only | ratio (ours / Open3D) | target |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for width, height in ((640, 400), (1280, 800)):
        frame = stereo_frame(width, height, rng)
        count = len(frame_to_points(frame))
        ours = statistics.median(times(lambda f=frame: frame_to_points(f), args.repeats))  # type: ignore[misc]
        theirs = statistics.median(times(open3d_points(frame), args.repeats))
        target = "<= 15 ms: " + ("met" if ours <= 0.015 else "MISSED") if width == 640 else "-"
        timings = f"{ours * 1e3:.1f} ms | {theirs * 1e3:.1f} ms | {ours / theirs:.2f}"
        lines.append(f"| {width}x{height} | {count} | {timings} | {target} |")

    path = sample_path(DEFAULT_RECORDING)

    def decode() -> int:
        return sum(1 for _ in open_source("recording", path=path))

    frames = decode()
    decode_time = statistics.median(times(decode, max(3, args.repeats // 3)))
    rate = frames / decode_time

    def decode_and_project() -> int:
        return sum(len(frame_to_points(f)) for f in open_source("recording", path=path))

    full_time = statistics.median(times(decode_and_project, max(3, args.repeats // 3)))
    lines += [
        "",
        "| shipped recording (640x480 Kinect) | frames | per frame | frames/s | x real time at 30 fps | target |",
        "|---|---:|---:|---:|---:|---|",
        f"| decode | {frames} | {decode_time / frames * 1e3:.2f} ms | {rate:.0f} | {rate / 30:.0f}x | >= 10x: "
        + ("met" if rate / 30 >= 10 else "MISSED")
        + " |",
        f"| decode + points + covariances (with incidence angles) | {frames} | {full_time / frames * 1e3:.1f} ms | "
        f"{frames / full_time:.0f} | {frames / full_time / 30:.1f}x | - |",
    ]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
