"""A session's live state shared by its WebSocket subscribers (:class:`LiveHub`), and the hubs of one app."""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from fusion import CloudSnapshot, Region
from fusion.next_views import OccupancyGrid
from service.live.protocol import ENDED_STATES, HubState, LiveOptions, LiveView
from service.pipeline import LIVE_REFRESH_NICENESS, lower_thread_priority
from service.planning import NoViewYet, view_to_dict
from service.sessions import Session

logger = logging.getLogger("scanfuse.live")
T = TypeVar("T")


class Subscriber:
    """One connection's wake-up flag, set from any thread through its event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop, options: LiveOptions) -> None:
        self.loop = loop
        self.options = options
        self.event = asyncio.Event()

    def wake(self) -> None:
        try:
            self.loop.call_soon_threadsafe(self.event.set)
        except RuntimeError:  # the loop is closed: the connection is gone
            pass


BEST_VIEW_MOVE_M = 0.05
BEST_VIEW_TURN_DEG = 10.0


def view_changed(before: dict[str, Any] | None, after: dict[str, Any]) -> bool:
    """Whether a next view (``view_to_dict``) moved or turned enough since ``before`` to tell the clients."""
    if before is None:
        return True
    old, new = np.array(before["pose"]).reshape(4, 4), np.array(after["pose"]).reshape(4, 4)
    turned = math.degrees(math.acos(min(1.0, max(-1.0, float(old[:3, 2] @ new[:3, 2])))))
    return bool(np.linalg.norm(old[:3, 3] - new[:3, 3]) > BEST_VIEW_MOVE_M or turned > BEST_VIEW_TURN_DEG)


class LiveHub:
    """A session's live state shared by its subscribers: the latest frame event, plus statistics and regions
    recomputed at most once per interval and only after new frames. While frames come, the statistics are computed
    on the session's worker, after a frame is fused and before it is told, so that the frame's message carries them
    as of itself (``_on_frame``); the regions on a thread of their own, at least three times their own query time
    apart, and only once a refresh of the statistics has finished since the last. Once no frame came for the
    regions' interval, both are computed at once, on threads of their own.
    While frames came within that interval, both are read as of the session's last live refresh (``Session.snapshot(
    live=True)``; the mean confidence and coverage then estimated for the cloud as it is, ``Session.
    estimate_confidence``), and computed once more, up to date, once they stop. With the regions, the best next
    view: its version changes only when the view does (moved ``BEST_VIEW_MOVE_M`` or turned ``BEST_VIEW_TURN_DEG``).
    """

    def __init__(
        self,
        session: Session,
        *,
        stats_interval_s: float,
        regions_interval_s: float,
        coverage_threshold: float,
        poll_s: float = 0.5,
    ) -> None:
        self.session = session
        self.stats_interval_s = stats_interval_s
        self.regions_interval_s = regions_interval_s
        self.coverage_threshold = coverage_threshold
        self.poll_s = poll_s
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stats_wake = threading.Event()
        self._busy = 0  # computations in progress (statistics, regions)
        self._subscribers: set[Subscriber] = set()
        self._closed = False
        self._frame: dict[str, Any] | None = None
        self._frame_version = 0
        self._stats: dict[str, Any] | None = None
        self._stats_version = 0
        self._regions: tuple[Region, ...] = ()
        self._regions_frames = 0
        self._regions_version = 0
        self._best_view: dict[str, Any] | None = None
        self._best_view_version = 0
        self._ended: tuple[str, str] | None = None
        self._stats_stale = True  # compute once for the first subscriber
        self._regions_stale = True
        self._last_frame_at = -math.inf
        self._next_stats = 0.0  # the worker computes no statistics before this (monotonic clock)
        self._accepted = 0  # frames fused since the hub started
        self._stats_accepted = 0  # of those, the ones fused when the last statistics were computed
        self._regions_refreshes = -1  # the cloud's refreshes when the last regions were computed
        self._thread = threading.Thread(target=self._run, name=f"live-{session.id}", daemon=True)
        self._stats_thread = threading.Thread(target=self._run_stats, name=f"live-stats-{session.id}", daemon=True)

    def start(self, first: Subscriber) -> int:
        """Listen to the session's frames, register the first subscriber, then start computing (in this order:
        a hub that computed before it had a subscriber would see no one asking for regions, and could end the
        stream of a stopped session without them); returns the frame version the subscriber starts after."""
        self.session.listeners.append(self._on_frame)
        version = self.add(first)
        self._thread.start()
        self._stats_thread.start()
        return version

    def close(self) -> None:
        """Stop listening and computing (does not wait for a computation in progress)."""
        try:
            self.session.listeners.remove(self._on_frame)
        except ValueError:
            pass
        with self._lock:
            self._closed = True
        self._wake.set()
        self._stats_wake.set()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)
        self._stats_thread.join(timeout)

    def add(self, subscriber: Subscriber) -> int:
        """Register a subscriber; returns the frame version it starts after."""
        with self._lock:
            self._subscribers.add(subscriber)
            self._wake.set()
            self._stats_wake.set()
            return self._frame_version

    def remove(self, subscriber: Subscriber) -> int:
        """Unregister a subscriber; returns how many are left."""
        with self._lock:
            self._subscribers.discard(subscriber)
            return len(self._subscribers)

    @property
    def subscribers(self) -> int:
        with self._lock:
            return len(self._subscribers)

    def state(self) -> HubState:
        with self._lock:
            return HubState(
                self._frame, self._frame_version, self._stats, self._stats_version,
                self._regions, self._regions_frames, self._regions_version, self._ended,
                self._best_view, self._best_view_version,
            )  # fmt: skip

    def _on_frame(self, event: dict[str, Any]) -> None:
        """Called on the session's worker thread after each frame: store and wake. When the statistics are due (an
        accepted frame at least ``stats_interval_s`` after the worker's last computation), they are computed here
        first (an estimate, 13-16 ms), so that this frame's message carries them as of itself, and no frame's message
        carries them as of a frame told more than the interval (and one computation) before it. A thread of their
        own waited behind the session's worker and those of the other sessions: with four stations on 2 cores their
        age reached 0.64-0.74 s (docs/BENCHMARKS.md)."""
        accepted = bool(event.get("accepted", True))
        now = time.monotonic()
        with self._lock:
            self._accepted += accepted
            due = accepted and not self._closed and now >= self._next_stats
        stats = self._computing(self._read_stats, live=True) if due else None
        with self._lock:  # both at once: no client is told these statistics before the frame they are as of
            if due:  # only the worker's computations set the pace: one between frames must not put this one off
                self._next_stats = time.monotonic() + self.stats_interval_s
            if stats is not None:
                self._stats = stats
                self._stats_version += 1
            self._frame = dict(event)
            self._frame_version += 1
            self._last_frame_at = time.monotonic()
            if accepted:
                self._stats_stale = self._regions_stale = True
            subscribers = list(self._subscribers)
        self._wake.set()
        self._stats_wake.set()
        for subscriber in subscribers:
            subscriber.wake()

    def _notify(self) -> None:
        with self._lock:
            subscribers = list(self._subscribers)
        for subscriber in subscribers:
            subscriber.wake()

    def _live(self) -> bool:
        """Whether a frame came within the regions' interval (and the session goes on): the statistics are then read
        as of the live refresh, since bringing them up to date would take the cores fusion needs (a full refresh)
        at every gap between two frames."""
        with self._lock:
            quiet_at = self._last_frame_at + self.regions_interval_s
        return time.monotonic() < quiet_at and self.session.state not in ENDED_STATES

    def _computing(self, compute: Callable[[bool], T], *, live: bool | None = None) -> T:
        """Run ``compute(live)`` (None: ``_live()``), counted as busy: the end is told only once nothing computes."""
        with self._lock:
            self._busy += 1
        try:
            return compute(self._live() if live is None else live)
        finally:
            with self._lock:
                self._busy -= 1

    def _run_stats(self) -> None:
        """The statistics between frames, on a thread of their own (a regions computation, up to seconds, never
        holds them up): the first subscriber's; an estimate for frames fused since the last computation once no
        frame came for ``stats_interval_s`` (the last ones of a burst, which came too soon after a computation for
        the worker to make one); and up to date once none came for ``regions_interval_s``. While frames come, the
        session's worker computes them (``_on_frame``)."""
        while True:
            with self._lock:
                if self._closed:
                    return
                owed = self._stats_stale  # an up-to-date computation is owed once frames stop
                newer = self._accepted > self._stats_accepted
                last_frame, next_stats = self._last_frame_at, self._next_stats
            now = time.monotonic()
            if self.session.state in ENDED_STATES or now >= last_frame + self.regions_interval_s:
                due_at = next_stats if owed else math.inf
            elif newer:
                due_at = max(next_stats, last_frame + self.stats_interval_s)
            else:
                due_at = last_frame + self.regions_interval_s if owed else math.inf
            wait = self.poll_s
            if now >= due_at:
                self._computing(self._compute_stats)
            else:
                wait = min(wait, due_at - now)
            self._check_end()
            self._stats_wake.wait(max(0.0, wait))
            self._stats_wake.clear()

    def _run(self) -> None:
        lower_thread_priority(LIVE_REFRESH_NICENESS)
        next_regions = 0.0
        first_regions = True
        while True:
            with self._lock:
                if self._closed:
                    return
                regions_due = self._regions_stale and any(s.options.regions_limit for s in self._subscribers)
                quiet_at = self._last_frame_at + self.regions_interval_s
            now = time.monotonic()
            waits = [self.poll_s]
            if regions_due and now < quiet_at and self.session.scan.cloud.refreshes == self._regions_refreshes:
                regions_due = False  # live, they would come from the same statistics: only positions and weights moved
                waits.append(quiet_at - now)  # then up to date once frames stop
            # the spacing leaves the cores to fusion: once no frame came for an interval, the regions catch up at once
            if regions_due and (now >= next_regions or now >= quiet_at):
                self._computing(self._compute_regions)
                # at least 3x the query's own time apart: on a large cloud (or with many sessions live) the regions
                # take at most a quarter of a core each, never the time fusion needs. Not after the first: a process's
                # first query also loads the compiled kernels (0.7 s against 0.07-0.18 s for the next ones, measured
                # on 3 frames of the recording), which would put off the next by seconds on a small cloud
                spent = 0.0 if first_regions else time.monotonic() - now
                first_regions = False
                next_regions = time.monotonic() + max(self.regions_interval_s, 3.0 * spent)
            elif regions_due:
                waits.append(min(next_regions, quiet_at) - now)
            self._check_end()
            self._wake.wait(max(0.0, min(waits)))
            self._wake.clear()

    def _compute_stats(self, live: bool) -> None:
        """``_read_stats``, told to the subscribers."""
        stats = self._read_stats(live)
        if stats is None:
            return
        with self._lock:
            self._stats = stats
            self._stats_version += 1
        self._notify()

    def _read_stats(self, live: bool) -> dict[str, Any] | None:
        """The statistics message's figures (None: nothing to tell). live: the mean confidence and coverage
        estimated from the cloud as it is now, while the cells' own statistics are as of the last live refresh
        (``refresh_stale_frames`` behind); computed again, exactly, once frames stop."""
        with self._lock:
            self._stats_stale = live  # frames fused from now on make it stale again
            self._stats_accepted = self._accepted
        summary = self.session.scan.summary
        cloud = self.session.scan.cloud
        frames, integrated = summary.frames - summary.frames_rejected, cloud.frames
        try:  # from the cells' statistics in place: no snapshot (while frames keep coming: as of the last refresh)
            mean, coverage, stale = self.session.confidence_summary(self.coverage_threshold, live=live)
            estimate = self.session.estimate_confidence(self.coverage_threshold) if live and stale > 0 else None
        except Exception:  # a failing read must not end the live view
            logger.exception("session %s: live statistics failed", self.session.id)
            return None
        cells = cloud.cells
        if not cells and self._stats is None:
            return None  # nothing fused yet: nothing to tell (the first frame computes them)
        stats: dict[str, Any] = {
            "mean_confidence": None if mean is None else round(mean, 6),
            "coverage": None if coverage is None else round(coverage, 6),
            "cells": cells,
            "frames_integrated": frames,
            "stale_frames": stale,
            "refresh_stale_frames": stale,
            "estimate": None,
        }
        if estimate is not None:
            stats.update(  # current as of the frames fused when it was taken (the cloud counts those since the read)
                mean_confidence=round(estimate.mean_confidence, 6),
                coverage=round(estimate.coverage, 6),
                frames_integrated=frames + max(0, estimate.frames - integrated),
                stale_frames=0,
                estimate={
                    "sampled_cells": estimate.sampled_cells,
                    "mean_confidence_se": round(estimate.mean_confidence_se, 6),
                    "coverage_se": round(estimate.coverage_se, 6),
                },
            )
        return stats

    def _compute_regions(self, live: bool) -> None:
        """live: from the statistics as of the last live refresh, and computed again once frames stop."""
        with self._lock:
            self._regions_stale = live
        summary = self.session.scan.summary
        frames = summary.frames - summary.frames_rejected
        refreshes = self.session.scan.cloud.refreshes
        try:  # one snapshot and one occupancy grid for the regions' views and the best next view
            snapshot = self.session.snapshot(live=live)
            grid = self.session.planning_grid(snapshot)
            regions = tuple(self.session.regions(snapshot=snapshot, grid=grid))
        except Exception:
            logger.exception("session %s: live regions failed", self.session.id)
            return
        best = self._best_next_view(snapshot, grid)
        with self._lock:
            self._regions = regions
            self._regions_refreshes = refreshes
            self._regions_frames = frames
            self._regions_version += 1
            if best is not None and view_changed(self._best_view, best):
                self._best_view = {**best, "frames_integrated": frames}
                self._best_view_version += 1
        self._notify()

    def _best_next_view(self, snapshot: CloudSnapshot, grid: OccupancyGrid | None) -> dict[str, Any] | None:
        try:
            views = self.session.next_views(1, snapshot=snapshot, grid=grid)
        except NoViewYet:
            return None
        except Exception:  # a failing plan must not end the live view
            logger.exception("session %s: live next view failed", self.session.id)
            return None
        return view_to_dict(views[0]) if views else None

    def _check_end(self) -> None:
        state = self.session.state
        if state not in ENDED_STATES:
            return
        with self._lock:
            if (
                self._ended is not None
                or self._busy
                or self._stats_stale
                or (self._regions_stale and self._wants_regions())
            ):
                return
            self._ended = (state, self.session.error)
        self._notify()

    def _wants_regions(self) -> bool:
        return any(s.options.regions_limit for s in self._subscribers)


@dataclass
class LiveHubs:
    """The hubs of one app, one per session with subscribers; a hub stops when its last subscriber leaves."""

    # the live statistics at most this often, computed before the frame whose message carries them: no frame's
    # message carries them as of a frame told more than this (and one computation) before it (each computation an
    # estimate while the refresh lags, 13-16 ms: LIVE_SAMPLE_BLOCKS)
    stats_interval_s: float = 0.15
    regions_interval_s: float = 1.0
    coverage_threshold: float = 0.7
    _hubs: dict[str, LiveHub] = field(default_factory=dict, init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False)

    def subscribe(self, session: Session, subscriber: Subscriber) -> tuple[LiveHub, LiveView]:
        with self._lock:
            hub = self._hubs.get(session.id)
            if hub is None or hub.session is not session:
                hub = LiveHub(
                    session,
                    stats_interval_s=self.stats_interval_s,
                    regions_interval_s=self.regions_interval_s,
                    coverage_threshold=self.coverage_threshold,
                )
                self._hubs[session.id] = hub
                version = hub.start(subscriber)
            else:
                version = hub.add(subscriber)
        return hub, LiveView(frame_version=version, regions_limit=subscriber.options.regions_limit)

    def unsubscribe(self, hub: LiveHub, subscriber: Subscriber) -> None:
        with self._lock:
            if hub.remove(subscriber) == 0:
                hub.close()
                if self._hubs.get(hub.session.id) is hub:
                    del self._hubs[hub.session.id]

    def clients(self, session_id: str) -> int:
        with self._lock:
            hub = self._hubs.get(session_id)
        return 0 if hub is None else hub.subscribers

    def close(self) -> None:
        with self._lock:
            hubs = list(self._hubs.values())
            self._hubs.clear()
        for hub in hubs:
            hub.close()
        for hub in hubs:
            hub.join(2.0)
