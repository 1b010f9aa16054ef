"""A scan session: frames from any ingest source -> points and covariances -> pose -> the fused cloud.

Frames with a pose (recordings, datasets) are fused as they are. Depth frames without one are tracked against
the fused model (``fusion.tracking``: projective point-to-plane ICP from a constant-velocity prior); the first
defines the world frame. A frame that fails any of tracking's checks is not fused, and the session is
``lost``: each later frame is relocalised against the model (from the last good pose, then by FPFH + RANSAC
global registration), a relocalised frame makes it ``relocalizing``, and tracking resumes (``tracking``) only
when the next frame tracks from that pose and passes every check. A fused frame's points carry its pose's
uncertainty (J Sigma_pose J^T). Point sets without a pose (not pinhole images) are registered by ICP against
the cloud (``fusion.register_frame``). Frames that fail are rejected and reported, never fused. With
gyroscope samples (``DepthFrame.gyro``: an OAK's IMU) the prior's rotation is theirs, integrated since the last
fused frame.

With fidelity weights on (the default), each depth frame's points carry the confidence of the frame's own
local fit over a 5x5 pixel window, times the sensor's confidence map when it has one (``frame_to_points``'s
``fit_radius_px``), and that confidence scales their fidelity weights (Sec. 6.2).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from fusion import CloudSnapshot, FusedCloud, register_frame
from fusion.poses import integrate_gyro
from fusion.seen_space import SeenSpace
from fusion.tracking import TrackingBounds, TrackingResult, predict_pose, track_depth
from ingest import DepthFrame, Frame, PointSet, frame_to_points
from ingest.backprojection import no_return_rays
from ingest.imu import GyroSamples
from ingest.noise import depth_sigmas

FIT_RADIUS_PX = 2  # the live frames' own fits: a 5x5 window (frame_to_points' fit_radius_px)
LIVE_REFRESH_S = 0.5  # while frames keep coming, the statistics are refreshed at most this often
CARVE_INTERVAL_S = 0.25  # a live camera's rays are carved into the seen-empty layers at most this often
TAKEN_VIEWS = 4096  # poses of the frames carved that a session keeps (the last 17 minutes at 4 a second)
# while frames keep coming, a refresh defers the cells whose moments changed by less than this (FusedCloud.refresh):
# on a sweep over the shipped recording, lambda within 0.0064 (p99) of the exact one, refreshes 0.74 -> 0.46 s
# (benchmarks/bench_live_refresh.py)
LIVE_MIN_CHANGE = 0.25
# while the live refresh lags, a live view estimates the current mean confidence and coverage from this many of the
# cloud's 4x4x4 blocks (FusedCloud.estimate_confidence): 13 ms under the cloud's lock on 2 cores, standard errors
# 0.011 (mean) and 0.016 (coverage) on 40 frames of the shipped recording at 1 cm with the statistics 15 frames behind,
# where bringing them up to date took 2.2 s (benchmarks/bench_live_estimate.py, docs/BENCHMARKS.md)
LIVE_SAMPLE_BLOCKS = 128
DEFAULT_FRAME_INTERVAL_S = 1 / 30  # for the speed bound when a frame's timestamp does not advance
TRACKING, LOST, RELOCALIZING = "tracking", "lost", "relocalizing"
TRACKING_STATES = (TRACKING, LOST, RELOCALIZING)
GLOBAL_VOXELS = 5  # global registration (relocalising) runs on a grid of this many cells
RANSAC_ITERATIONS = 20_000  # about 0.3 s (a guess only: tracking verifies it)
GLOBAL_INTERVAL_S = 1.0  # while lost, a global registration at most this often (other frames: from the last pose)
# a relocalised frame must explain this share of the model's view from its pose (fusion.tracking.TrackingBounds)
RELOCALISED_MODEL_COVERAGE = 0.85
logger = logging.getLogger("scanfuse.pipeline")
T = TypeVar("T")
# live refreshes running at once in this process, over all sessions: each uses the cores it can and copies the cells'
# moments (~150 bytes a cell), so more at once would take the cores fusion needs and add their copies' memory
LIVE_REFRESH_SLOTS = threading.BoundedSemaphore(max(1, (os.cpu_count() or 2) // 2))
# a live refresh's kernel runs at this niceness (on a thread of its own, with the compiled kernel's threads it starts;
# taking the moments and putting the statistics back, under the cloud's lock, keep normal priority): it takes the
# cores fusion and the server leave idle, so that frames keep their latency while the statistics catch up
# (docs/BENCHMARKS.md, "Live at sensor rate")
LIVE_REFRESH_NICENESS = 10
GYRO_MAX_GAP_S = 0.05  # gyroscope samples further apart (or from the frames) are not trusted as the prior
GYRO_KEEP_S = 1.0
MAX_PRIOR_FRACTION = 3.0  # the motion prior extrapolates at most 3 intervals (a gap beyond: slower, not farther)


def lower_thread_priority(niceness: int) -> None:
    """Run the calling thread, and the threads it starts from now on, at ``niceness`` at least (Linux: per thread;
    elsewhere or when refused, nothing changes). Unprivileged, a thread cannot get its priority back: lower it only
    on a thread of its own for the work (``run_at_lower_priority``)."""
    if not hasattr(os, "setpriority") or sys.platform != "linux":
        return
    thread = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, thread, max(niceness, os.getpriority(os.PRIO_PROCESS, thread)))
    except OSError:
        logger.debug("could not lower this thread's priority", exc_info=True)


def run_at_lower_priority(work: Callable[[], T], *, niceness: int, name: str) -> T:
    """``work()`` on a thread of its own at ``niceness`` (``lower_thread_priority``), waited for: its result, or
    its exception raised here."""
    outcome: list[Any] = []

    def target() -> None:
        lower_thread_priority(niceness)
        try:
            outcome.append((True, work()))
        except BaseException as exc:  # handed to the caller
            outcome.append((False, exc))

    thread = threading.Thread(target=target, name=name, daemon=True)
    thread.start()
    thread.join()
    ok, value = outcome[0]
    if not ok:
        raise value
    return value  # type: ignore[no-any-return]


def _kernel_at_lower_priority(kernel: Callable[[], int]) -> int:
    return run_at_lower_priority(kernel, niceness=LIVE_REFRESH_NICENESS, name="stats-kernel")


@dataclass(frozen=True)
class FrameOutcome:
    """What happened to one frame. For depth frames without a pose: ``tracking`` is the session's state after
    it; fitness is the share of its pixels that found the model and rmse its point-to-plane rms (m);
    pose_sigma_m / pose_sigma_deg the largest translation / rotation sigma of its pose's covariance (fused
    frames); tracking_seconds the pose's part of ``seconds``; prior_deviation_m / _deg how far the pose found
    lies from the prior (the motion model's, or the gyroscope's rotation)."""

    seq: int
    timestamp: float
    points: int
    accepted: bool
    reason: str = ""
    fitness: float | None = None
    rmse: float | None = None
    seconds: float = 0.0
    tracking: str | None = None
    pose_sigma_m: float | None = None
    pose_sigma_deg: float | None = None
    tracking_seconds: float | None = None
    prior_deviation_m: float | None = None
    prior_deviation_deg: float | None = None


@dataclass
class SessionSummary:
    """What a session has done so far: every frame offered, the rejected ones among them, the points fused."""

    frames: int = 0
    frames_rejected: int = 0
    points: int = 0
    seconds: float = 0.0
    rejected: list[FrameOutcome] = field(default_factory=list)

    @property
    def frames_integrated(self) -> int:
        return self.frames - self.frames_rejected

    def count(self, outcome: FrameOutcome) -> None:
        self.frames += 1
        self.seconds += outcome.seconds
        if outcome.accepted:
            self.points += outcome.points
        else:
            self.frames_rejected += 1
            self.rejected.append(outcome)


@dataclass(frozen=True, eq=False)
class CameraView:
    """The camera of the last depth frame fused: intrinsics K (3, 3) of a width x height image, its noise model and
    the pose T_world_camera (4, 4) it was fused at (the next views are planned for this camera, from there)."""

    K: NDArray[np.float64]
    width: int
    height: int
    noise: Any
    pose: NDArray[np.float64]


@dataclass(frozen=True)
class _Placement:
    """Where a frame's points went: fused (``accepted``) or not, and why; ICP's fit when it was registered."""

    accepted: bool
    reason: str = ""
    fitness: float | None = None
    rmse: float | None = None
    pose_covariance: NDArray[np.float64] | None = None
    tracking_seconds: float | None = None  # the pose's part: tracking (and relocalising) the frame
    tracked: TrackingResult | None = None  # the last tracking of the frame


class ScanSession:
    """Fuses a stream of frames; one per scanning session. Not thread-safe for writers; snapshots are.

    ``_pose`` is the camera pose (4, 4) of the last frame fused without a pose of its own (the first such frame
    defines the world frame, identity), ``_pose_before`` the one before it (the motion prior), ``_pose_time``
    its timestamp. ``tracking`` is None until a depth frame without a pose comes, then one of
    ``TRACKING_STATES``. With ``fidelity``, ``points_options`` default ``fit_radius_px`` to ``FIT_RADIUS_PX``, and
    the points' confidence scales their fidelity weights; without, no fit is computed. ``tracking_options``:
    fields of ``fusion.tracking.TrackingBounds``. ``record_poses``: keep each tracked pose in ``tracked_poses``.
    ``seen_voxel_cells``: record the space frames saw empty on voxels of this many cells (``seen``, a
    ``fusion.seen_space.SeenSpace``) and what depth frames' rays crossed without a return up to
    ``no_return_range_m`` (``missed``), from a frame at most every ``carve_interval_s`` of frame time (consecutive
    frames of a 30 fps camera see nearly the same space); None: neither. ``camera`` is the ``CameraView`` of the
    last depth frame fused; ``taken_views()`` the poses of the last ``TAKEN_VIEWS`` frames carved (the planner does
    not expect a view taken already to reveal anything new).
    """

    def __init__(
        self,
        *,
        voxel_size: float = 0.01,
        fidelity: bool = True,
        points_options: dict[str, Any] | None = None,
        registration_options: dict[str, Any] | None = None,
        tracking_options: dict[str, Any] | None = None,
        kernel_sigma_cells: float | None = None,
        record_poses: bool = True,
        seen_voxel_cells: int | None = None,
        no_return_range_m: float = 1.5,
        carve_interval_s: float = CARVE_INTERVAL_S,
    ) -> None:
        sigma = None if kernel_sigma_cells is None else kernel_sigma_cells * voxel_size  # None: FusedCloud's default
        self.cloud = FusedCloud(voxel_size, kernel_sigma_m=sigma, fidelity=fidelity)
        self.seen = None if seen_voxel_cells is None else SeenSpace(seen_voxel_cells * voxel_size)
        self.missed = None if seen_voxel_cells is None else SeenSpace(seen_voxel_cells * voxel_size)
        self.no_return_range_m = float(no_return_range_m)
        self.carve_interval_s = float(carve_interval_s)
        self._carved_at = -math.inf  # frame time of the last frame whose rays were carved
        self._taken: collections.deque[NDArray[np.float64]] = collections.deque(maxlen=TAKEN_VIEWS)
        self._taken_lock = threading.Lock()
        self.camera: CameraView | None = None
        self.points_options = {"fit_radius_px": FIT_RADIUS_PX if fidelity else None, **(points_options or {})}
        self.registration_options = dict(registration_options or {})
        self.tracking_bounds = TrackingBounds(**(tracking_options or {}))  # TypeError names an unknown bound
        # after a loss there is no motion prior: only the speed bound holds, and the frame must explain the model
        self._unbounded = dataclasses.replace(
            self.tracking_bounds,
            max_prior_deviation_m=math.inf,
            max_prior_deviation_deg=math.inf,
            min_model_coverage=max(self.tracking_bounds.min_model_coverage, RELOCALISED_MODEL_COVERAGE),
        )
        self.summary = SessionSummary()
        self.tracking: str | None = None
        self._pose: NDArray[np.float64] | None = None
        self._pose_before: NDArray[np.float64] | None = None
        self._pose_time = self._time_before = 0.0
        self._global_at = -math.inf  # frame time of the last global registration
        self._gyro = GyroSamples.empty()  # recent gyroscope samples, camera frame (frames' ``gyro``)
        self._candidate: tuple[NDArray[np.float64], float] | None = None  # relocalised (pose, time), unconfirmed
        # seq -> pose of each frame fused without one (``record_poses``; a server's endless sessions keep none)
        self.tracked_poses: dict[int, NDArray[np.float64]] = {}
        self.record_poses = record_poses
        self.last_refresh_s = 0.0  # how long the last live refresh took
        self._refresh_started_at = -math.inf
        self._refresher: threading.Thread | None = None
        self._refresher_lock = threading.Lock()

    def start_refresh_if_due(self, *, more_coming: bool, interval_s: float = LIVE_REFRESH_S) -> bool:
        """Refresh the statistics on a thread of its own: one at a time per session, at most once per
        ``interval_s`` (from start to start), and only when one of the process's ``LIVE_REFRESH_SLOTS`` is free.
        While frames keep coming it defers the cells that changed by less than ``LIVE_MIN_CHANGE``; once they stop
        it takes in every change. Fusion goes on meanwhile (the refresh works on a copy of the moments and its
        kernel releases the GIL); readers see the last finished refresh, or refresh themselves once frames stop.
        True when one was started."""
        with self._refresher_lock:
            if self._refresher is not None and self._refresher.is_alive():
                return False
            stale = self.cloud.stale_frames > 0 or (not more_coming and self.cloud.deferred_cells > 0)
            if not stale or time.monotonic() - self._refresh_started_at < interval_s:
                return False
            if not LIVE_REFRESH_SLOTS.acquire(blocking=False):  # another session's is running: at a later frame
                return False
            self._refresh_started_at = time.monotonic()
            change = LIVE_MIN_CHANGE if more_coming else 0.0
            self._refresher = threading.Thread(
                target=self._refresh_live, args=(change, more_coming), name="stats", daemon=True
            )
            self._refresher.start()
            return True

    def _refresh_live(self, min_change: float, more_coming: bool) -> None:
        start = time.perf_counter()
        try:  # while frames keep coming, the next one copies into the same buffers
            self.cloud.refresh(min_change=min_change, run_kernel=_kernel_at_lower_priority, keep_buffers=more_coming)
        except Exception:  # a failed refresh leaves the last statistics; the next one (or the final) tries again
            logger.exception("a live refresh of the statistics failed")
        finally:
            LIVE_REFRESH_SLOTS.release()
        self.last_refresh_s = time.perf_counter() - start

    def add_frame(self, frame: Frame, *, stride: int | None = None) -> FrameOutcome:
        """Fuse one frame (registering it first when it has no pose); the outcome says whether it was fused.
        stride: this frame's pixel stride, instead of ``points_options``' (a server shedding load)."""
        start = time.perf_counter()
        options = self.points_options if stride is None else {**self.points_options, "stride": stride}
        points = frame_to_points(frame, **options)
        placement = self._place(frame, points)
        if placement.accepted and isinstance(frame, DepthFrame):
            self._saw(frame, points, options)
        sigma_m = sigma_deg = None
        if placement.pose_covariance is not None:
            covariance = placement.pose_covariance
            sigma_deg = math.degrees(math.sqrt(max(float(np.linalg.eigvalsh(covariance[:3, :3])[-1]), 0.0)))
            sigma_m = math.sqrt(max(float(np.linalg.eigvalsh(covariance[3:, 3:])[-1]), 0.0))
        outcome = FrameOutcome(
            seq=points.seq,
            timestamp=points.timestamp,
            points=len(points),
            accepted=placement.accepted,
            reason=placement.reason,
            fitness=placement.fitness,
            rmse=placement.rmse,
            seconds=time.perf_counter() - start,
            tracking=self.tracking,
            pose_sigma_m=sigma_m,
            pose_sigma_deg=sigma_deg,
            tracking_seconds=placement.tracking_seconds,
            prior_deviation_m=None if placement.tracked is None else placement.tracked.prior_deviation_m,
            prior_deviation_deg=None if placement.tracked is None else placement.tracked.prior_deviation_deg,
        )
        self.summary.count(outcome)
        return outcome

    def snapshot(self) -> CloudSnapshot:
        return self.cloud.snapshot()

    def _saw(self, frame: DepthFrame, points: PointSet, options: dict[str, Any]) -> None:
        """Remember the camera of a fused depth frame; record the space its rays crossed (``carve_interval_s``)."""
        pose = frame.pose if frame.pose is not None else self._pose
        if pose is None:
            return
        height, width = frame.shape
        self.camera = CameraView(K=frame.K, width=width, height=height, noise=frame.noise, pose=np.array(pose))
        since = frame.timestamp - self._carved_at
        if self.seen is None or self.missed is None or 0 <= since < self.carve_interval_s:
            return  # a frame whose clock went back is carved: a new recording, or a restart
        self._carved_at = frame.timestamp
        world = points.points if points.in_world else points.points @ pose[:3, :3].T + pose[:3, 3]
        self.seen.carve(pose[:3, 3], world)
        ends = no_return_rays(
            frame,
            pose=pose,
            range_m=self.no_return_range_m,
            max_rays=self.missed.max_rays,
            min_depth_m=float(options.get("min_depth_m", 0.0)),
            max_depth_m=float(options.get("max_depth_m", math.inf)),
        )
        self.missed.carve(pose[:3, 3], ends, margin_voxels=0.0)
        with self._taken_lock:
            self._taken.append(np.array(pose, dtype=np.float64))

    def taken_views(self) -> NDArray[np.float64]:
        """(M, 4, 4) camera-to-world poses of the last frames carved (at most ``TAKEN_VIEWS``), oldest first."""
        with self._taken_lock:
            return np.array(self._taken, dtype=np.float64).reshape(-1, 4, 4)

    def _place(self, frame: Frame, points: PointSet) -> _Placement:
        """Fuse ``points`` where they belong: as they are (already in the world frame), at the world's origin
        (the first frame without a pose), where tracking or ICP places them against the cloud, or nowhere."""
        if len(points) == 0:
            return _Placement(accepted=False, reason="no valid pixels in the frame")
        confidence = points.confidence if self.cloud.fidelity else None
        if points.in_world:
            self.cloud.integrate(points.points, points.covariances, viewpoint=points.viewpoint, confidence=confidence)
            return _Placement(accepted=True)
        if self.cloud.cells == 0:
            self._pose, self._pose_before, self._pose_time = np.eye(4), None, points.timestamp
            self.tracking = TRACKING if isinstance(frame, DepthFrame) else None
            self._record_pose(points.seq, self._pose)
            self.cloud.integrate(points.points, points.covariances, pose=self._pose, confidence=confidence)
            return _Placement(accepted=True)
        if isinstance(frame, DepthFrame):
            return self._track(frame, points, confidence, time.perf_counter())
        initial = self._pose if self._pose is not None else np.eye(4)
        result = register_frame(self.cloud.snapshot(), points.points, initial_pose=initial, **self.registration_options)
        if result.accepted:
            self._pose = result.pose
            self._record_pose(points.seq, np.array(result.pose))
            self.cloud.integrate(points.points, points.covariances, pose=result.pose, confidence=confidence)
        return _Placement(result.accepted, result.reason, result.fitness, result.rmse)

    def _track(self, frame: DepthFrame, points: PointSet, confidence: NDArray[Any] | None, start: float) -> _Placement:
        """Track a depth frame without a pose against the model (the states: the class's docstring)."""
        if frame.gyro is not None:
            self._gyro = self._gyro.joined(frame.gyro).since(min(self._pose_time, frame.timestamp) - GYRO_KEEP_S)
        last = self._pose if self._pose is not None else np.eye(4)
        track = _Tracker(frame, self.cloud, self.tracking_bounds)
        if self.tracking == RELOCALIZING and self._candidate is not None:
            candidate, when = self._candidate  # no motion prior yet: only the speed bound
            result = track(predicted=candidate, previous=candidate, dt_s=frame.timestamp - when, bounds=self._unbounded)
            if not result.accepted:
                self.tracking, self._candidate = LOST, None
                return _rejected(result, "lost: the relocalised pose was not confirmed", start)
            self._pose_before, self._time_before = candidate, when
        elif self.tracking == LOST:
            relocalised = self._relocalise(track, frame, points, last)
            if relocalised.accepted:
                self.tracking, self._candidate = RELOCALIZING, (np.array(relocalised.pose), frame.timestamp)
                return _rejected(relocalised, "relocalised: waiting for the next frame to confirm", start)
            return _rejected(relocalised, "lost", start)
        else:
            dt = frame.timestamp - self._pose_time
            before = self._pose_time - self._time_before
            fraction = dt / before if dt > 0 and before > 0 else 1.0
            predicted = predict_pose(last, self._pose_before, fraction=min(fraction, MAX_PRIOR_FRACTION))
            turned = self._gyro_rotation(frame.timestamp)
            if turned is not None:  # the gyroscope's rotation since the last pose, instead of the constant one
                predicted = predicted.copy()
                predicted[:3, :3] = last[:3, :3] @ turned
            result = track(predicted=predicted, previous=last, dt_s=dt)
            if not result.accepted:
                self.tracking = LOST
                return _rejected(result, "tracking lost", start)
            self._pose_before, self._time_before = last, self._pose_time
        seconds = time.perf_counter() - start
        self.tracking, self._candidate = TRACKING, None
        self._pose, self._pose_time = np.array(result.pose), frame.timestamp
        self._record_pose(frame.seq, self._pose)
        self.cloud.integrate(
            points.points,
            points.covariances,
            pose=result.pose,
            confidence=confidence,
            pose_covariance=result.covariance,
        )
        return _Placement(True, "", result.inlier_ratio, result.rmse_m, np.array(result.covariance), seconds, result)

    def _record_pose(self, seq: int, pose: NDArray[np.float64]) -> None:
        if self.record_poses:
            self.tracked_poses[seq] = pose

    def _gyro_rotation(self, until: float) -> NDArray[np.float64] | None:
        """R_last_now (3, 3) from the gyroscope samples between the last fused pose and ``until``, or None when
        they do not cover that time (no IMU, or a gap longer than ``GYRO_MAX_GAP_S``)."""
        samples = self._gyro.since(self._pose_time)
        if len(samples) == 0 or samples.timestamps[0] > self._pose_time + GYRO_MAX_GAP_S:
            return None
        if (
            until - samples.timestamps[-1] > GYRO_MAX_GAP_S
            or np.diff(samples.timestamps).max(initial=0.0) > GYRO_MAX_GAP_S
        ):
            return None
        return np.asarray(integrate_gyro(samples.timestamps, samples.rates, start=self._pose_time, end=until))

    def _relocalise(self, track: _Tracker, frame: DepthFrame, points: PointSet, last: NDArray[Any]) -> TrackingResult:
        """A pose for a frame after a loss: tracked from the last good pose (turned by the gyroscope when there is
        one) with no motion prior, else (at most
        every ``GLOBAL_INTERVAL_S`` of frame time) from a global registration (FPFH features + RANSAC) of the frame
        against the model; speed bounded by the time since the last good frame."""
        unbounded = self._unbounded
        dt = frame.timestamp - self._pose_time
        start_from = last.copy()
        turned = self._gyro_rotation(frame.timestamp)
        if turned is not None:  # the camera's turn since the last good frame, when the gyroscope saw it all
            start_from[:3, :3] = last[:3, :3] @ turned
        result = track(predicted=start_from, previous=last, dt_s=dt, bounds=unbounded)
        if result.accepted or frame.timestamp - self._global_at < GLOBAL_INTERVAL_S:
            return result
        self._global_at = frame.timestamp
        guess = _global_registration(points.points, self.cloud, voxel=GLOBAL_VOXELS * self.cloud.voxel_size)
        if guess is None:
            return result
        return track(predicted=guess, previous=last, dt_s=dt, bounds=unbounded)


class _Tracker:
    """``track_depth`` of one frame against the cloud as it is now, with any prior."""

    def __init__(self, frame: DepthFrame, cloud: FusedCloud, bounds: TrackingBounds) -> None:
        self.frame, self.bounds = frame, bounds
        self.positions, self.weights = cloud.cell_means()
        self.voxel_size = cloud.voxel_size

    def __call__(
        self, *, predicted: NDArray[Any], previous: NDArray[Any], dt_s: float, bounds: TrackingBounds | None = None
    ) -> TrackingResult:
        return track_depth(
            self.frame.depth,
            K=self.frame.K,
            sigma_m=self._sigmas,
            model_positions=self.positions,
            model_weights=self.weights,
            voxel_size=self.voxel_size,
            predicted_pose=predicted,
            previous_pose=previous,
            dt_s=dt_s if dt_s > 0 else DEFAULT_FRAME_INTERVAL_S,
            bounds=bounds or self.bounds,
        )

    def _sigmas(self, depth: NDArray[np.float32]) -> NDArray[np.float32]:
        return depth_sigmas(self.frame.noise, depth=depth, focal_px=float(self.frame.K[0, 0]))


def _rejected(result: TrackingResult, state: str, start: float) -> _Placement:
    reason = f"{state}: {result.reason}" if result.reason else state
    return _Placement(False, reason, result.inlier_ratio, result.rmse_m, None, time.perf_counter() - start, result)


def _global_registration(points_sensor: NDArray[Any], cloud: FusedCloud, *, voxel: float) -> NDArray[Any] | None:
    """T_world_sensor (4, 4) from Open3D's FPFH + RANSAC feature matching of a frame's points (N, 3, sensor
    frame) against the model's cells on a grid of ``voxel``, or None when it finds nothing; a guess only (the
    caller verifies it by tracking)."""
    import open3d as o3d  # lazily: only a lost session needs it

    registration = o3d.pipelines.registration
    clouds = []
    for array in (points_sensor, cloud.cell_means()[0]):
        downsampled = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(array))).voxel_down_sample(voxel)
        downsampled.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        clouds.append(downsampled)
    if min(len(c.points) for c in clouds) < 50:
        return None
    features = [
        registration.compute_fpfh_feature(
            c, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100), list(range(len(c.points)))
        )
        for c in clouds
    ]
    found = registration.registration_ransac_based_on_feature_matching(
        clouds[0],
        clouds[1],
        features[0],
        features[1],
        True,
        1.5 * voxel,
        registration.TransformationEstimationPointToPoint(False),
        3,
        [
            registration.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            registration.CorrespondenceCheckerBasedOnDistance(1.5 * voxel),
        ],
        registration.RANSACConvergenceCriteria(RANSAC_ITERATIONS, 0.999),
    )
    if found.fitness <= 0:
        return None
    return np.asarray(found.transformation, dtype=np.float64)


def replay(
    frames: Iterable[Frame], session: ScanSession, *, progress: Callable[[FrameOutcome], None] | None = None
) -> SessionSummary:
    """Run every frame of a source through the session."""
    for frame in frames:
        outcome = session.add_frame(frame)
        if progress is not None:
            progress(outcome)
    return session.summary
