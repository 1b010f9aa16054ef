"""Tracking a camera without poses (issue 17): scanfuse's frame-to-model tracking side by side with Open3D's
multi-scale point-to-plane RGB-D odometry (frame to frame), on the same frames in the same run.

    .venv/bin/python benchmarks/bench_tracking.py [--repeats 3] [--data ../shared/data]

Sequences: the shared 7-Scenes RedKitchen frames 0-20 (30 Hz) and every 10th frame 0-300 (3 Hz, up to 12 cm
between frames), their poses dropped; and synthetic ones with exact poses (``open_source("synthetic")``, 640x480,
structured-light noise): a box orbited at 0.5 degrees a frame (30 Hz), the same with a sudden jump of 108
degrees round the orbit after 20 frames, and a featureless plane.

scanfuse: ``ScanSession`` (1 cm cells, every 2nd pixel fused) frame by frame; its time per frame is the tracking
step alone (``FrameOutcome.tracking_seconds``: the model's cells read, the frame tracked and checked), the
peer's is its odometry call; both median over frames and over ``--repeats`` runs. Errors are the camera
position's distance from the recorded (or exact) pose, both relative to the first frame: RMSE and max over the
frames each method kept (Open3D keeps every frame: it has no failure check). BLAS has one thread, as in the
``scanfuse`` command (``service.runtime``). The last table checks the recorded
7-Scenes poses themselves: frames 100-170 at their recorded pose and at the pose tracking finds, against the
cells of frames 0-90 fused at their recorded poses.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
from _machine import machine  # run as a script: benchmarks/ is on sys.path

from fusion import FusedCloud
from fusion.poses import rigid_inverse
from fusion.tracking import track_depth
from ingest import DepthFrame, frame_to_points, open_source
from ingest.noise import depth_sigmas
from service.pipeline import ScanSession
from service.runtime import limit_blas_threads

SEVEN_SCENES = "7scenes-redkitchen-subset"


def seven_scenes(data: Path, *, every: int, last: int) -> list[DepthFrame]:
    frames = open_source("dataset", path=data / SEVEN_SCENES)
    return [f for f in frames if f.seq % every == 0 and f.seq <= last]  # type: ignore[misc]


def synthetic(scene: str, seqs: list[int]) -> list[DepthFrame]:
    source: Any = open_source("synthetic", scene=scene, frames=720, width=640, height=480, focal_px=520.0, seed=3)
    return [dataclasses.replace(source.frame(s), seq=k, timestamp=k / 30) for k, s in enumerate(seqs)]


def errors_of(poses: dict[int, np.ndarray], truth: dict[int, np.ndarray]) -> list[float]:
    origin = rigid_inverse(truth[min(truth)])
    return [float(np.linalg.norm(p[:3, 3] - (origin @ truth[seq])[:3, 3])) for seq, p in poses.items()]


def run_scanfuse(frames: list[DepthFrame]) -> dict[str, Any]:
    session = ScanSession(voxel_size=0.01, points_options={"stride": 2})
    seconds, states = [], []
    for frame in frames:
        outcome = session.add_frame(dataclasses.replace(frame, pose=None))
        states.append(outcome.tracking)
        if outcome.tracking_seconds is not None:
            seconds.append(outcome.tracking_seconds)
    return {"poses": dict(session.tracked_poses), "seconds": seconds, "final": session.tracking}


def rgbd(frame: DepthFrame) -> Any:
    depth = np.nan_to_num(frame.depth, nan=0.0, posinf=0.0).astype(np.float32)
    colour = np.zeros((*depth.shape, 3), np.float32)  # point-to-plane uses the depth only
    return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(colour), o3d.t.geometry.Image(depth))


def run_open3d(frames: list[DepthFrame]) -> dict[str, Any]:
    """Frame-to-frame multi-scale point-to-plane odometry, chained: T_world_k = T_world_(k-1) T_(k-1)_k."""
    odometry = o3d.t.pipelines.odometry
    intrinsics = o3d.core.Tensor(frames[0].K, o3d.core.float64)  # type: ignore[call-overload]  # (Open3D's stubs)
    pose, poses, seconds = np.eye(4), {frames[0].seq: np.eye(4)}, []
    previous = rgbd(frames[0])
    for frame in frames[1:]:
        current = rgbd(frame)
        start = time.perf_counter()
        result = odometry.rgbd_odometry_multi_scale(
            current, previous, intrinsics, depth_scale=1.0, depth_max=4.0, method=odometry.Method.PointToPlane
        )
        seconds.append(time.perf_counter() - start)
        pose = pose @ result.transformation.numpy()
        poses[frame.seq] = pose
        previous = current
    return {"poses": poses, "seconds": seconds, "final": "-"}


def summarise(runs: list[dict[str, Any]], truth: dict[int, np.ndarray]) -> dict[str, Any]:
    last = runs[-1]
    errors = errors_of(last["poses"], truth)
    return {
        "rmse_cm": 100 * float(np.sqrt(np.mean(np.square(errors)))),
        "max_cm": 100 * max(errors),
        "ms": 1000 * statistics.median([statistics.median(r["seconds"]) for r in runs]),
        "kept": len(last["poses"]),
        "over_5cm": sum(e > 0.05 for e in errors),
        "final": last["final"],
    }


def recorded_pose_check(data: Path) -> list[tuple[int, float, float, float]]:
    """(seq, shift of the tracked pose from the recorded one (cm), rms residual at the recorded pose and at the
    tracked one (mm)) for 7-Scenes frames 100-170 against the cells of frames 0-90 at their recorded poses."""
    frames = seven_scenes(data, every=10, last=170)
    cloud = FusedCloud(0.01)
    for frame in (f for f in frames if f.seq <= 90):
        points = frame_to_points(frame, stride=2, max_depth_m=4.0)
        cloud.integrate(points.points, points.covariances, viewpoint=frame.pose[:3, 3])  # type: ignore[index]
    positions, weights = cloud.cell_means()
    rows = []
    for frame in (f for f in frames if f.seq >= 100):
        if frame.pose is None:
            raise SystemExit("bench_tracking: the shipped recording's frames have poses")
        common: dict[str, Any] = {
            "K": frame.K,
            "sigma_m": depth_sigmas(frame.noise, depth=frame.depth, focal_px=float(frame.K[0, 0])),
            "model_positions": positions,
            "model_weights": weights,
            "voxel_size": 0.01,
            "predicted_pose": frame.pose,
            "previous_pose": frame.pose,
            "dt_s": 1 / 3,
        }
        at_recorded = track_depth(frame.depth, **common, iterations=(0, 0, 0))
        tracked = track_depth(frame.depth, **common)
        shift = float(np.linalg.norm(tracked.pose[:3, 3] - frame.pose[:3, 3]))
        rows.append((frame.seq, 100 * shift, 1000 * at_recorded.rmse_m, 1000 * tracked.rmse_m))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[1] / ".." / "shared" / "data")
    args = parser.parse_args()
    limit_blas_threads()  # as the scanfuse command runs (service/runtime.py); Open3D uses its own threads
    sequences = {
        "7-Scenes 0-20 (30 Hz)": seven_scenes(args.data, every=1, last=20),
        "7-Scenes every 10th, 0-300 (3 Hz)": seven_scenes(args.data, every=10, last=300),
        "synthetic box, 0.5 deg/frame (30 Hz), 60 frames": synthetic("box", list(range(60, 120))),
        "synthetic box, a jump of 108 deg after 20 frames": synthetic(
            "box", list(range(60, 80)) + list(range(296, 306))
        ),
        "synthetic plane, 20 frames": synthetic("plane", list(range(0, 20))),
    }
    run_scanfuse(sequences["synthetic box, 0.5 deg/frame (30 Hz), 60 frames"][:3])  # compiled before timing
    rows = []
    for name, frames in sequences.items():
        truth = {f.seq: f.pose for f in frames}
        ours = [run_scanfuse(frames) for _ in range(args.repeats)]
        peer = [run_open3d(frames) for _ in range(args.repeats)]
        rows.append((name, len(frames), summarise(ours, truth), summarise(peer, truth)))  # type: ignore[arg-type]

    print(f"Machine: {machine()}; Open3D {o3d.__version__}; {datetime.date.today().isoformat()}; medians of "
          f"{args.repeats} runs.\n")  # fmt: skip
    print("| frames | scanfuse: ATE RMSE / max (cm) | ms per frame | fused | > 5 cm | final state | Open3D "
          "odometry: ATE RMSE / max (cm) | ms per frame | > 5 cm | time ratio (scanfuse / Open3D) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, count, a, b in rows:
        print(f"| {name} | {a['rmse_cm']:.2f} / {a['max_cm']:.2f} | {a['ms']:.1f} | {a['kept']}/{count} "
              f"| {a['over_5cm']} | {a['final']} | {b['rmse_cm']:.2f} / {b['max_cm']:.2f} | {b['ms']:.1f} "
              f"| {b['over_5cm']} | {a['ms'] / b['ms']:.2f} |")  # fmt: skip
    print("\nThe recorded 7-Scenes poses against the model fused at them (frames 0-90):\n")
    print("| frame | tracked pose's shift from the recorded one (cm) | rms residual at the recorded pose (mm) "
          "| at the tracked pose (mm) |")  # fmt: skip
    print("| --- | --- | --- | --- |")
    for seq, shift, recorded, tracked in recorded_pose_check(args.data):
        print(f"| {seq} | {shift:.1f} | {recorded:.1f} | {tracked:.1f} |")


if __name__ == "__main__":
    main()
