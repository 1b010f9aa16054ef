"""A scan session: frames from any ingest source -> points and covariances -> pose -> the fused cloud.

Frames with a pose (recordings, datasets) are fused as they are. Frames without one are registered by
point-to-plane ICP against the fused cloud, starting from the previous pose; the first frame defines the
world frame. Frames that fail to register are rejected and reported, never fused.

With fidelity weights on (the default), each depth frame's points carry the confidence of the frame's own
local fit over a 5x5 pixel window, times the sensor's confidence map when it has one (``frame_to_points``'s
``fit_radius_px``), and that confidence scales their fidelity weights (Sec. 6.2).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion import CloudSnapshot, FusedCloud, register_frame
from ingest import Frame, PointSet, frame_to_points

FIT_RADIUS_PX = 2  # the live frames' own fits: a 5x5 window (frame_to_points' fit_radius_px)
LIVE_REFRESH_S = 0.5  # while frames keep coming, the statistics are refreshed at most this often


@dataclass(frozen=True)
class FrameOutcome:
    """What happened to one frame."""

    seq: int
    timestamp: float
    points: int
    accepted: bool
    reason: str = ""
    fitness: float | None = None
    rmse: float | None = None
    seconds: float = 0.0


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


@dataclass(frozen=True)
class _Placement:
    """Where a frame's points went: fused (``accepted``) or not, and why; ICP's fit when it was registered."""

    accepted: bool
    reason: str = ""
    fitness: float | None = None
    rmse: float | None = None


class ScanSession:
    """Fuses a stream of frames; one per scanning session. Not thread-safe for writers; snapshots are.

    ``_pose`` is the camera pose (4, 4) of the last frame registered without a pose of its own: the first such
    frame defines the world frame (identity), each later one starts ICP from the pose before it.
    With ``fidelity``, ``points_options`` default ``fit_radius_px`` to ``FIT_RADIUS_PX``, and the points'
    confidence scales their fidelity weights; without, no fit is computed.
    """

    def __init__(
        self,
        *,
        voxel_size: float = 0.01,
        fidelity: bool = True,
        points_options: dict[str, Any] | None = None,
        registration_options: dict[str, Any] | None = None,
        kernel_sigma_cells: float | None = None,
    ) -> None:
        sigma = None if kernel_sigma_cells is None else kernel_sigma_cells * voxel_size  # None: FusedCloud's default
        self.cloud = FusedCloud(voxel_size, kernel_sigma_m=sigma, fidelity=fidelity)
        self.points_options = {"fit_radius_px": FIT_RADIUS_PX if fidelity else None, **(points_options or {})}
        self.registration_options = dict(registration_options or {})
        self.summary = SessionSummary()
        self._pose: NDArray[np.float64] | None = None
        self._refreshed_at = -math.inf
        self.last_refresh_s = 0.0

    def refresh_if_due(self, *, more_coming: bool, interval_s: float = LIVE_REFRESH_S) -> bool:
        """Bring the cloud's statistics up to date when nothing more is waiting, else when ``interval_s`` has
        passed since the last refresh and at least as long as that refresh took (so that fusing frames keeps at
        least half of the time while they keep coming). True when it refreshed."""
        if self.cloud.stale_frames == 0:
            return False
        since = time.monotonic() - self._refreshed_at
        if more_coming and since < max(interval_s, self.last_refresh_s):
            return False
        start = time.perf_counter()
        self.cloud.refresh()
        self.last_refresh_s = time.perf_counter() - start
        self._refreshed_at = time.monotonic()
        return True

    def add_frame(self, frame: Frame) -> FrameOutcome:
        """Fuse one frame (registering it first when it has no pose); the outcome says whether it was fused."""
        start = time.perf_counter()
        points = frame_to_points(frame, **self.points_options)
        placement = self._place(points)
        outcome = FrameOutcome(
            seq=points.seq,
            timestamp=points.timestamp,
            points=len(points),
            accepted=placement.accepted,
            reason=placement.reason,
            fitness=placement.fitness,
            rmse=placement.rmse,
            seconds=time.perf_counter() - start,
        )
        self.summary.count(outcome)
        return outcome

    def snapshot(self) -> CloudSnapshot:
        return self.cloud.snapshot()

    def _place(self, points: PointSet) -> _Placement:
        """Fuse ``points`` where they belong: as they are (already in the world frame), at the world's origin
        (the first frame without a pose) or where ICP registers them against the cloud (or nowhere)."""
        if len(points) == 0:
            return _Placement(accepted=False, reason="no valid pixels in the frame")
        confidence = points.confidence if self.cloud.fidelity else None
        if points.in_world:
            self.cloud.integrate(points.points, points.covariances, viewpoint=points.viewpoint, confidence=confidence)
            return _Placement(accepted=True)
        if self.cloud.cells == 0:
            self._pose = np.eye(4)
            self.cloud.integrate(points.points, points.covariances, pose=self._pose, confidence=confidence)
            return _Placement(accepted=True)
        initial = self._pose if self._pose is not None else np.eye(4)
        result = register_frame(self.cloud.snapshot(), points.points, initial_pose=initial, **self.registration_options)
        if result.accepted:
            self._pose = result.pose
            self.cloud.integrate(points.points, points.covariances, pose=result.pose, confidence=confidence)
        return _Placement(result.accepted, result.reason, result.fitness, result.rmse)


def replay(
    frames: Iterable[Frame], session: ScanSession, *, progress: Callable[[FrameOutcome], None] | None = None
) -> SessionSummary:
    """Run every frame of a source through the session."""
    for frame in frames:
        outcome = session.add_frame(frame)
        if progress is not None:
            progress(outcome)
    return session.summary
