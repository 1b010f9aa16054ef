"""One scan session of the server: its fusion state, fed by a worker thread through a bounded queue.

A push session's worker fuses the frames the station pushes (journaled first, ``service.storage.journal``);
a source session's worker reads its source to the end, reopening a live camera that goes away. HTTP-free: the
routes translate these errors into status codes.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fusion import CloudSnapshot, ConfidenceEstimate, Region, RegionState, update_regions
from fusion.next_views import NextView, OccupancyGrid
from ingest import DepthFrame, DeviceError, Frame, IngestError, open_source
from service.pipeline import LIVE_SAMPLE_BLOCKS, ScanSession
from service.planning import plan_next_views, region_views, shared_grid
from service.sessions.limits import (
    QuotaExceeded,
    SessionLimits,
    StationLoad,
    expected_seconds,
    folder_bytes,
    frame_bytes,
    shed_stride,
)
from service.sessions.sources import loops, source_options
from service.storage.journal import JournalError, SessionJournal
from service.storage.records import save_session

_STOP = object()
RECONNECT_DELAY_S = 3.0
# a push session whose last frame came less than this ago is still streaming, even with nothing queued at the moment
# (at 30 frames/s fusion that keeps up empties the queue between frames): its live refreshes go on deferring
PUSH_QUIET_S = 0.5
FUSE_SECONDS_WEIGHT = 0.2  # of the newest frame in the moving average of a stride's fusion time
# a stride's fusion time is judged by its own figure while a frame was fused at it within this long, else by the
# recent strides' (scaled by their pixels): a stride left under load keeps the figure it had then
FUSE_SECONDS_FRESH_S = 2.0
# a full queue's retry after (s), shortest and longest: said over the ingest stream, whose stations send again at
# once (a POST's Retry-After header is whole seconds: 1)
RETRY_S = (0.01, 1.0)
FRAME_INTERVAL_FRAMES = 16  # the last frames whose sequence numbers and timestamps give the camera's interval
logger = logging.getLogger("scanfuse.sessions")


class SessionNotFound(KeyError):
    """No session with that id belongs to the caller."""


class SessionBusy(RuntimeError):
    """The session's queue is full: the station pushes faster than fusion keeps up. ``retry_after_s``: when a
    place is expected to free (the frame being fused done, by its stride's recent time)."""

    def __init__(self, message: str, *, retry_after_s: float = 1.0) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class SessionClosed(RuntimeError):
    """The session no longer accepts frames."""


@dataclass
class _Push:
    """A frame waiting to be committed, and then its outcome: its stride, or why it was not taken."""

    frame: DepthFrame
    outcome: int | Exception | None = None


@dataclass
class Session:
    """A running scan: its fusion state, its worker and what it has done.

    ``listeners`` are called from the worker thread after every frame with an event dict: session, seq,
    accepted, reason, latency_s (push or read -> fused), frames_integrated, frames_rejected, points,
    queue_depth, stride (the frame's pixel stride), tracking, pose_sigma_m/_deg. They must be quick (hand off to
    another thread or loop).

    A push session sheds load before it refuses frames: while frames wait for fusion, each new one is fused at
    a coarser pixel stride (``shed_stride``, up to ``limits.max_shed_stride``): by the frames waiting, and by when
    it would be fused (the frames ahead of it at the time this session's recent frames took at their strides,
    ``fuse_seconds``, against ``limits.shed_latency_s``); with none waiting, when the frame alone would take
    longer than ``limits.shed_idle_latency_s``; and, with ``limits.shed_frame_share``, whenever a finer stride
    would take longer than that share of the interval the session's camera makes frames at. Each frame's stride
    is journaled with it, so that a restart fuses every frame as it was fused. ``strides`` counts the frames fused
    at each stride.
    """

    id: str
    station: str
    source: dict[str, Any]
    scan: ScanSession
    queue_size: int
    region_options: dict[str, Any]
    planner_options: dict[str, Any] = field(default_factory=dict)  # PlannerSettings' fields
    state: str = "running"
    error: str = ""
    created: float = field(default_factory=time.time)
    frames_received: int = 0
    disconnects: int = 0  # a live camera that went away mid-stream (then reconnected or still "reconnecting")
    _queue: queue.Queue[Any] = field(init=False)
    _worker: threading.Thread | None = field(default=None, init=False)
    _regions: list[Region] = field(default_factory=list, init=False)  # the last query's, with the planner's views
    _region_state: RegionState | None = field(default=None, init=False)  # what the next query reuses
    _regions_lock: threading.Lock = field(default_factory=threading.Lock, init=False)
    listeners: list[Callable[[dict[str, Any]], None]] = field(default_factory=list, init=False)
    parameters: dict[str, Any] = field(default_factory=dict)  # the fusion parameters, saved with the session
    folder: Path | None = None
    journal: SessionJournal | None = None
    # a stopped source session being rebuilt after a restart from the first ``replay_frames`` frames of its source
    replay_frames: int | None = None
    ended: bool = False  # the worker is done: frames_received is final
    # what a restore found damaged in the journal: damaged_frames (skipped), torn_write, quarantine (or None)
    journal_damage: dict[str, Any] | None = None
    limits: SessionLimits = field(default_factory=SessionLimits)
    load: StationLoad | None = None  # the station's frames waiting for fusion, over all its sessions
    station_disk_bytes: Callable[[], int] | None = None  # what the station's sessions hold on disk now
    passes: int = 0  # passes a looping recording has read, over restarts
    failed_before: str | None = None  # a restored session that had failed (why): it comes back failed
    reconnect_attempts: int = 0
    _away_since: float | None = field(default=None, init=False)  # time.time() the camera went away
    _stored_bytes: int | None = field(default=None, init=False)
    _push_lock: threading.Lock = field(default_factory=threading.Lock, init=False)  # held while a group commits
    _pending: list[_Push] = field(default_factory=list, init=False)  # pushed frames waiting for the push lock
    _pending_lock: threading.Lock = field(default_factory=threading.Lock, init=False)
    _save_lock: threading.Lock = field(default_factory=threading.Lock, init=False)
    strides: dict[int, int] = field(default_factory=dict, init=False)  # stride -> frames fused at it
    last_stride: int | None = field(default=None, init=False)
    _last_push_at: float = field(default=-math.inf, init=False)  # time.monotonic() of the last frame queued
    # stride -> a moving average of how long this session's frames took to fuse at it, s (the live load included);
    # a new session starts from its station's last one's (at the same voxel size), so that its first frames shed too
    fuse_seconds: dict[int, float] = field(default_factory=dict)
    _fuse_seconds_at: dict[int, float] = field(default_factory=dict, init=False)  # stride -> monotonic() of its last
    _queued_strides: dict[int, int] = field(default_factory=dict, init=False)  # stride -> frames queued at it
    _fusing: tuple[int, float] | None = field(default=None, init=False)  # (stride, time.monotonic() it began)
    _backlog_lock: threading.Lock = field(default_factory=threading.Lock, init=False)
    # (seq, timestamp) of the last frames pushed, for the camera's frame interval (under the push lock)
    _arrivals: deque[tuple[int, float]] = field(default_factory=lambda: deque(maxlen=FRAME_INTERVAL_FRAMES), init=False)
    camera_interval_s: float | None = field(default=None, init=False)  # of pushed frames (``_frame_budget_s``)

    def __post_init__(self) -> None:
        self._queue = queue.Queue(maxsize=self.queue_size)

    def start(
        self,
        frames: Iterable[Frame] | None,
        *,
        restored: Iterable[tuple[DepthFrame, int | None]] | None = None,
        restored_count: int = 0,
    ) -> None:
        """Run the worker: a source's frames, or pushed frames (after ``restored`` (frame, stride) entries of the
        journal: ``service.storage.journal_scan.journal_entries``, ``restored_count`` of them). The restored
        frames count as received from the start, before they are fused again: a station that lost an
        acknowledgement in a restart reads ``frames_received`` to know whether to send its frame again."""
        target = self._run_push if frames is None else self._run_source
        args = (restored or [], restored_count) if frames is None else (frames,)
        if frames is None:
            with self._push_lock:
                self.frames_received += restored_count
        self._worker = threading.Thread(target=target, args=args, name=f"session-{self.id}", daemon=True)
        self._worker.start()

    def push(self, frame: DepthFrame) -> int:
        """Journal a station's frame durably, then queue it for fusion; returns the pixel stride it will be
        fused at (``shed_stride``). SessionBusy / StationBusy (retry) /
        QuotaExceeded (a full session or disk share) / SessionClosed / ValueError (a frame from another
        sensor) / JournalFull (no room on the data disk) / JournalError leave nothing written and nothing
        counted."""
        outcome = self.push_frames([frame])[0]
        if isinstance(outcome, Exception):
            raise outcome
        return outcome

    def push_frames(self, frames: Sequence[DepthFrame]) -> list[int | Exception]:
        """``push`` for frames that arrived together, in order, with one journal commit (group commit: one fsync
        per file for all of them; each is durable before this returns). For each frame, the stride it will be
        fused at or the exception ``push`` would raise for it; the others are taken all the same.

        Concurrent callers share commits too: whoever gets the session's push lock commits every frame waiting
        for it, in the order they came."""
        pushes = [_Push(frame) for frame in frames]
        with self._pending_lock:
            self._pending.extend(pushes)
        with self._push_lock:
            with self._pending_lock:
                group, self._pending = self._pending, []
            self._commit(group)  # empty when an earlier holder committed ours with its own
        return [
            RuntimeError(f"session {self.id}: frame #{push.frame.seq} was not committed")  # its committer failed
            if push.outcome is None
            else push.outcome
            for push in pushes
        ]

    def _commit(self, group: list[_Push]) -> None:
        """Check and write each frame of ``group``, then sync them and queue them (under the push lock)."""
        taken: list[tuple[_Push, int, int]] = []  # (push, stride, bytes)
        for push in group:
            try:
                stride, nbytes = self._write(push.frame, ahead=[stride for _, stride, _ in taken])
            except Exception as exc:  # this frame's refusal: the others go on
                push.outcome = exc
                continue
            push.outcome = stride
            taken.append((push, stride, nbytes))
        if not taken:
            return
        try:
            if self.journal is not None:
                self.journal.sync()
        except JournalError as exc:
            self.error = str(exc)
            for push, _, nbytes in taken:
                push.outcome = exc
                self._release(nbytes)
            return
        self._last_push_at = time.monotonic()
        for push, stride, nbytes in taken:
            with self._backlog_lock:
                self._queued_strides[stride] = self._queued_strides.get(stride, 0) + 1
            self._queue.put_nowait((push.frame, self._last_push_at, nbytes, stride))
            self.frames_received += 1

    def _write(self, frame: DepthFrame, *, ahead: list[int]) -> tuple[int, int]:
        """Check one frame and write it to the journal for its group's sync: (its stride, its bytes). ``ahead``:
        the strides of the frames of its group taken before it (not queued until the sync)."""
        if self.state != "running" or self.source.get("kind") != "push":
            raise SessionClosed(f"session {self.id} is {self.state} and takes no pushed frames")
        if self._queue.qsize() + len(ahead) >= self.queue_size:
            raise SessionBusy(
                f"session {self.id} has {self.queue_size} frames waiting", retry_after_s=self._place_free_in()
            )
        self._check_quotas()
        stride = self._stride_for_push(ahead, frame_budget_s=self._frame_budget_s(frame.seq, frame.timestamp))
        nbytes = frame_bytes(frame)
        if self.load is not None:
            self.load.reserve(self.station, nbytes)
        try:
            if self.journal is not None:
                self.journal.write(frame, stride=None if stride == self.base_stride else stride)
        except JournalError as exc:
            self.error = str(exc)
            self._release(nbytes)
            raise
        except BaseException:
            self._release(nbytes)
            raise
        return stride, nbytes

    @property
    def base_stride(self) -> int:
        """The session's own pixel stride (SCANFUSE_INGEST__STRIDE), which shedding multiplies."""
        return int(self.scan.points_options.get("stride") or 1)

    def _frame_budget_s(self, seq: int, timestamp: float) -> float:
        """``limits.shed_frame_share`` of the interval this session's camera makes frames at, with frame ``seq``
        pushed now: the time over the sequence numbers that its last ``FRAME_INTERVAL_FRAMES`` frames span, by
        their timestamps (the camera's clock; a PNG pushed without one has the time it came). Frames a station
        dropped while it waited for the server leave gaps in both, and a recording streamed faster than it was
        made keeps its camera's interval. inf while off or not known (fewer than 4 frames since one came with a
        number or a timestamp not above the last's: sent again, or another source)."""
        arrivals = self._arrivals
        if arrivals and (seq <= arrivals[-1][0] or not timestamp > arrivals[-1][1]):
            arrivals.clear()
        arrivals.append((seq, float(timestamp)))
        interval = None
        if len(arrivals) >= 4:
            (first_seq, first_at), (last_seq, last_at) = arrivals[0], arrivals[-1]
            interval = (last_at - first_at) / (last_seq - first_seq)
        self.camera_interval_s = interval  # what the status tells (read without the push lock: one assignment)
        share = self.limits.shed_frame_share
        return math.inf if not share or interval is None else share * interval

    def _stride_for_push(self, ahead: list[int], *, frame_budget_s: float = math.inf) -> int:
        """The stride of the next frame, after the frames queued, the one fusing and ``ahead`` (its group's
        frames before it, at their strides): as if they had come one by one, so an idle worker fuses the first
        of them at once rather than it waiting. frame_budget_s: ``_frame_budget_s``."""
        seconds = self._recent_fuse_seconds()
        with self._backlog_lock:  # the frames ahead: waiting, and the one being fused (handed over under this lock)
            queued, fusing = dict(self._queued_strides), self._fusing
        if ahead and fusing is None and not any(queued.values()):
            fusing = (ahead[0], time.monotonic())
            ahead = ahead[1:]
        for stride in ahead:
            queued[stride] = queued.get(stride, 0) + 1
        backlog = sum(n * expected_seconds(stride, seconds) for stride, n in queued.items())
        if fusing is not None:  # what it has left, by its stride's time
            backlog += max(0.0, expected_seconds(fusing[0], seconds) - (time.monotonic() - fusing[1]))
        return shed_stride(
            sum(queued.values()),
            self.queue_size,
            base=self.base_stride,
            most=self.limits.max_shed_stride,
            fusing=fusing is not None,
            backlog_s=backlog,
            seconds=seconds,
            latency_s=self.limits.shed_latency_s,
            idle_latency_s=self.limits.shed_idle_latency_s,
            frame_budget_s=frame_budget_s,
        )

    def _recent_fuse_seconds(self) -> dict[int, float]:
        """``fuse_seconds`` of the strides a frame was fused at within ``FUSE_SECONDS_FRESH_S`` (all of them when
        none was, or for a session's start from its station's last): ``expected_seconds`` takes the others from
        these, scaled by their pixels, so a session that fused coarser under load comes back to full resolution."""
        now = time.monotonic()
        seconds, at = dict(self.fuse_seconds), dict(self._fuse_seconds_at)
        fresh = {stride: s for stride, s in seconds.items() if now - at.get(stride, -math.inf) <= FUSE_SECONDS_FRESH_S}
        return fresh or seconds

    def _place_free_in(self) -> float:
        """Seconds until the worker is expected to take the next queued frame, freeing a place: what the frame it
        fuses has left, by its stride's recent time (``RETRY_S`` bounds: a worker between frames or a figure
        not yet measured gives the shortest)."""
        with self._backlog_lock:
            fusing = self._fusing
        if fusing is None:
            return RETRY_S[0]
        left = expected_seconds(fusing[0], dict(self.fuse_seconds)) - (time.monotonic() - fusing[1])
        return min(max(left, RETRY_S[0]), RETRY_S[1])

    def _check_quotas(self) -> None:
        """QuotaExceeded when the session's cloud or the station's disk share is full. Checked before each frame,
        so the frames already queued (at most ``queue_size``) may still take a cloud past its limit."""
        cells, most = self.scan.cloud.cells, self.limits.max_cells_per_session
        if cells >= most:
            raise QuotaExceeded(
                f"session {self.id} holds {cells} cells, the most a session may (SCANFUSE_SERVER__MAX_CELLS_PER_"
                "SESSION): stop it and start a new session"
            )
        if self.station_disk_bytes is not None:
            used, share = self.station_disk_bytes(), self.limits.station_disk_bytes
            if used >= share:
                raise QuotaExceeded(
                    f"this station's sessions hold {used} bytes on disk, its share is {share} "
                    "(SCANFUSE_SERVER__STATION_DISK_BYTES): delete sessions it no longer needs"
                )

    def _release(self, nbytes: int) -> None:
        if self.load is not None:
            self.load.release(self.station, nbytes)

    def disk_bytes(self) -> int:
        """Bytes of this session's files on disk (its journal as it grows; a finished session's folder, read once)."""
        if self.journal is not None:
            return self.journal.size_bytes
        if self._stored_bytes is None:
            self._stored_bytes = 0 if self.folder is None else folder_bytes(self.folder)
        return self._stored_bytes

    def stop(self) -> None:
        """Stop taking frames (queued ones are still fused); a push session's recording is finished at once
        (MCAP summary and footer), so that its folder is a complete recording from then on."""
        if self.state in ("running", "reconnecting"):  # a camera session may be waiting for its device
            with self._push_lock:  # no push is half-way through the journal
                self.state = "stopping"
                if self.journal is not None:
                    self.journal.close()
            try:
                self._queue.put_nowait(_STOP)
            except queue.Full:
                pass

    def save(self) -> None:
        """Write session.json (with a data dir). A source session that has ended records how many frames it
        read, so that a restart rebuilds its cloud from the same frames of a replayable source."""
        with self._save_lock:  # the worker (at its end) and the API (stop, shutdown) both save
            if self.folder is None:
                return
            # "stopping" is the station's stop, saved as what it comes to: its frames are on disk already
            state = "stopped" if self.state == "stopping" else self.state
            data: dict[str, Any] = {"id": self.id, "station": self.station, "source": self.source, "state": state}
            if loops(self.source):
                data["passes"] = self.passes
            if self.replay_frames is not None:  # still being rebuilt (or stopped meanwhile): it had stopped
                data.update(state="stopped", frames_read=self.replay_frames)
            elif self.ended and self.source.get("kind") != "push":
                data["frames_read"] = self.frames_received
            if self.failed_before is not None or state == "failed":  # failed stays failed, whatever a crash meets
                data.update(state="failed", error=self.failed_before or self.error)
            save_session(self.folder, {**data, **self.parameters})

    def close_journal(self) -> None:
        """Finish the journal's recording; under the push lock, so that no push is half-way through it."""
        with self._push_lock:
            if self.journal is not None:
                self.journal.close()

    def pass_read(self, passes: int) -> None:
        """A looping source has read its ``passes``-th pass (of this run): counted and saved."""
        self.passes += 1
        try:
            self.save()
        except OSError as exc:
            logger.error("session %s: cannot record its pass %d: %s", self.id, self.passes, exc)

    def forget_folder(self) -> Path | None:
        """Detach the session from its folder (which the caller removes): no later save brings it back."""
        with self._save_lock:
            folder, self.folder = self.folder, None
            return folder

    def wait(self, timeout: float | None = None) -> None:
        if self._worker is not None:
            self._worker.join(timeout)

    @property
    def queue_depth(self) -> int:
        return self._queue.qsize()

    def _run_push(self, restored: Iterable[tuple[DepthFrame, int | None]], restored_count: int) -> None:
        replayed = 0
        for frame, stride in restored:
            replayed += 1
            self._fuse(frame, time.monotonic(), stride)
        if replayed != restored_count:  # the journal changed on disk since it was scanned: count what came back
            logger.warning("session %s: %d of its %d journaled frames restored", self.id, replayed, restored_count)
            with self._push_lock:
                self.frames_received += replayed - restored_count
        while True:
            item = self._queue.get()
            if item is _STOP or self.state not in ("running", "stopping"):
                self._release(0 if item is _STOP else item[2])
                break
            frame, received, nbytes, stride = item
            with self._backlog_lock:
                self._queued_strides[stride] -= 1
                self._fusing = (stride, time.monotonic())
            try:
                self._fuse(frame, received, stride)
            finally:
                self._fusing = None
                self._release(nbytes)
            if self.state == "stopping" and self._queue.empty():
                break
        self._drain()
        self.state = "stopped" if self.state != "failed" else "failed"
        self._end_as_before()
        self.ended = True

    def _drain(self) -> None:
        """Give back the station's share held by frames still queued (a deleted session's)."""
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if item is not _STOP:
                self._release(item[2])

    def _end_as_before(self) -> None:
        """A restored session that had failed ends failed again, with its cause."""
        if self.failed_before is not None:
            self.state, self.error = "failed", self.failed_before

    def _run_source(self, frames: Iterable[Frame]) -> None:
        """Fuse a source to its end, or until the cloud holds ``max_cells_per_session`` cells. A live camera that
        goes away is reopened every few seconds (state "reconnecting") until it is back, the session is stopped
        or ``reconnect_timeout_s`` has passed (then "failed")."""
        while True:
            try:
                self._fuse_source(frames)
                break
            except DeviceError as exc:
                if not self._wait_for_device(exc):
                    break
                frames = open_source(str(self.source["kind"]), **source_options(self.source))
            except (IngestError, ValueError, RuntimeError) as exc:
                self.state, self.error = "failed", str(exc)
                break
        if self.state != "failed":
            self.state = "stopped"
        self._end_as_before()
        self.ended = True
        try:
            self.save()
        except OSError as exc:
            logger.error("session %s: cannot record that it ended: %s", self.id, exc)

    def _fuse_source(self, frames: Iterable[Frame]) -> None:
        for frame in frames:
            if self.state not in ("running", "reconnecting"):
                return
            if self.state == "reconnecting":  # the device is back (a stop meanwhile wins)
                self.state, self._away_since, self.reconnect_attempts = "running", None, 0
            self.frames_received += 1
            self._fuse(frame, time.monotonic())
            cells, most = self.scan.cloud.cells, self.limits.max_cells_per_session
            if cells >= most:
                self.error = (
                    f"stopped at {cells} cells, the most a session may hold (SCANFUSE_SERVER__MAX_CELLS_PER_SESSION)"
                )
                return

    def _wait_for_device(self, exc: DeviceError) -> bool:
        """The camera went away (or was never there): wait before the next try. False when the session should end:
        stopped meanwhile, or away for longer than ``reconnect_timeout_s`` (then failed, saying so)."""
        if self.state not in ("running", "reconnecting"):
            return False
        if self.state == "running":
            self.disconnects += 1
            self._away_since = time.time()
        away = time.time() - (self._away_since or time.time())
        timeout = self.limits.reconnect_timeout_s
        if away >= timeout:
            self.state = "failed"
            self.error = (
                f"the camera has not come back in {away:.0f} s (SCANFUSE_SERVER__RECONNECT_TIMEOUT_S = {timeout:g}); "
                f"gave up after {self.reconnect_attempts} attempts: {exc}"
            )
            logger.error("session %s: %s", self.id, self.error)
            return False
        self.state, self.error = "reconnecting", str(exc)
        logger.warning("session %s: %s; reconnecting in %.1f s", self.id, exc, RECONNECT_DELAY_S)
        time.sleep(min(RECONNECT_DELAY_S, max(0.0, timeout - away)))
        self.reconnect_attempts += 1
        return self.state == "reconnecting"  # else stopped or deleted while waiting

    def _fuse(self, frame: Frame, received: float, stride: int | None = None) -> None:
        accepted, reason = True, ""
        pose_sigma: tuple[float | None, float | None] = (None, None)
        stride = stride or self.base_stride
        self.last_stride = stride
        self.strides[stride] = self.strides.get(stride, 0) + 1
        try:
            outcome = self.scan.add_frame(frame, stride=stride)
            before = self.fuse_seconds.get(stride)
            self.fuse_seconds[stride] = (
                outcome.seconds if before is None else before + FUSE_SECONDS_WEIGHT * (outcome.seconds - before)
            )
            self._fuse_seconds_at[stride] = time.monotonic()
            accepted, reason = outcome.accepted, outcome.reason
            pose_sigma = (outcome.pose_sigma_m, outcome.pose_sigma_deg)
            self.scan.start_refresh_if_due(more_coming=self.streaming())  # on its own thread: fusion goes on
        except ValueError as exc:  # a frame that cannot be fused is rejected; the session goes on
            self.scan.summary.frames += 1
            self.scan.summary.frames_rejected += 1
            accepted, reason = False, str(exc)
            self.error = f"frame #{getattr(frame, 'seq', '?')} rejected: {exc}"
        summary = self.scan.summary
        event = {
            "session": self.id,
            "seq": int(getattr(frame, "seq", -1)),
            "accepted": accepted,
            "reason": reason,
            "latency_s": time.monotonic() - received,
            "frames_integrated": summary.frames_integrated,
            "frames_rejected": summary.frames_rejected,
            "points": summary.points,
            "queue_depth": self.queue_depth,
            "stride": stride,
            "tracking": self.scan.tracking,
            "pose_sigma_m": pose_sigma[0],
            "pose_sigma_deg": pose_sigma[1],
        }
        for listener in list(self.listeners):
            try:
                listener(event)
            except Exception:  # a broken listener must not stop fusion
                logger.exception("session %s: a frame listener failed", self.id)

    def _more_coming(self) -> bool:
        """Whether frames keep coming: a source session's, or pushed frames waiting in the queue."""
        running = self.state in ("running", "reconnecting", "stopping")
        return running and (self.source.get("kind") != "push" or self.queue_depth > 0)

    def streaming(self) -> bool:
        """Whether frames keep coming, counting a push session as streaming for ``PUSH_QUIET_S`` after its last
        frame: what live views go by (a REST read goes by ``_more_coming``: nothing queued, so up to date)."""
        if self._more_coming():
            return True
        pushed = self.source.get("kind") == "push" and self.state == "running"
        return pushed and time.monotonic() - self._last_push_at < PUSH_QUIET_S

    def snapshot(self, *, live: bool = False) -> CloudSnapshot:
        """The fused cloud. While frames keep coming (or with ``live``: a live view's read while frames came
        recently), as of the last refresh of its statistics (refreshed on a thread of their own at most every
        ``LIVE_REFRESH_S``, while fusion goes on: ``ScanSession.start_refresh_if_due``); once they stop, brought
        up to date."""
        return self.scan.cloud.snapshot(refresh=not (live or self._more_coming()))

    def confidence_summary(self, threshold: float, *, live: bool = False) -> tuple[float | None, float | None, int]:
        """(mean confidence, share of cells at or above ``threshold``, stale frames) of the cloud's statistics,
        read in place (``FusedCloud.confidence_summary``): as of the last refresh while frames keep coming (or
        with ``live``), else brought up to date first."""
        cloud = self.scan.cloud
        if not (live or self._more_coming()):
            cloud.refresh()
        mean, coverage, _cells, stale = cloud.confidence_summary(threshold)
        return mean, coverage, stale

    def estimate_confidence(self, threshold: float) -> ConfidenceEstimate | None:
        """The current mean confidence and coverage, estimated from ``LIVE_SAMPLE_BLOCKS`` blocks of the cloud as
        it is now (``FusedCloud.estimate_confidence``): what a live view says while the refresh lags."""
        return self.scan.cloud.estimate_confidence(threshold, blocks=LIVE_SAMPLE_BLOCKS)

    def regions(self, *, snapshot: CloudSnapshot | None = None, grid: OccupancyGrid | None = None) -> list[Region]:
        """Current low-confidence regions; ids persist across calls while a region persists. Each call relabels only
        the cubes of the grid along which regions are cut where the cloud changed since the last
        (``fusion.update_regions``). snapshot, grid: this session's ``snapshot()`` and its ``planning_grid``, when
        the caller plans next views from them too (None: taken here)."""
        snapshot = self.snapshot() if snapshot is None else snapshot
        with self._regions_lock:
            self._region_state = update_regions(snapshot, self._region_state, **self.region_options)
            found = list(self._region_state.regions)
            standoff = float(self.region_options.get("standoff_m", 0.5))
            self._regions = region_views(
                self.scan, snapshot, found, options=self.planner_options, standoff_m=standoff, grid=grid
            )
            return list(self._regions)

    def next_views(
        self, k: int, *, snapshot: CloudSnapshot | None = None, grid: OccupancyGrid | None = None
    ) -> list[NextView]:
        """The ``k`` best next views, best first (``service.planning``); NoViewYet before a depth frame was fused.
        snapshot, grid: as ``regions``' (None: the cloud's ``surface``, which holds what ``snapshot()`` holds)."""
        cloud = snapshot if snapshot is not None else self.scan.cloud.surface(refresh=not self._more_coming())
        return plan_next_views(self.scan, cloud, k=k, options=self.planner_options, grid=grid)

    def planning_grid(self, snapshot: CloudSnapshot) -> OccupancyGrid | None:
        """The occupancy grid that ``regions`` and ``next_views`` plan on, built once for both (``service.planning.
        shared_grid``); None when they would build different ones or none can be built (they then say why)."""
        try:
            return shared_grid(self.scan, snapshot, self.planner_options)
        except ValueError:
            return None

    def status(self, *, refresh: bool = True) -> dict[str, Any]:
        """What ``GET /sessions/{id}`` says. refresh: bring the statistics up to date first when nothing is queued
        (a read of this session); False reads them as of their last refresh (``stale_frames`` says how many frames
        ago): a listing of every session, which the live page polls, must not refresh each streaming session's
        cloud (on a 600 k-cell cloud whose live refreshes defer most cells, one exact refresh takes seconds of CPU)."""
        summary = self.scan.summary
        # the state first: once it says stopped, the counters read after it are final. From counters, never a
        # snapshot; the statistics as of their last refresh while frames keep coming, else brought up to date.
        state = self.state
        frames, rejected, points = summary.frames, summary.frames_rejected, summary.points
        cloud = self.scan.cloud
        if refresh and not self._more_coming():
            cloud.refresh()
        return {
            "id": self.id,
            "station": self.station,
            "state": state,
            "error": self.error,
            "source": self.source,
            "frames_received": self.frames_received,
            "disconnects": self.disconnects,
            "frames_integrated": frames - rejected,
            "frames_rejected": rejected,
            "points": points,
            "cells": cloud.cells,
            "voxel_size_m": cloud.voxel_size,
            "mean_confidence": cloud.mean_confidence if cloud.cells else None,
            "kernel_sigma_m": cloud.kernel_sigma_m,
            "stale_frames": cloud.stale_frames,
            "tracking": self.scan.tracking,
            "queue_depth": self.queue_depth,
            "stride": self.last_stride,
            "strides": {str(k): v for k, v in sorted(dict(self.strides).items())},
            "fuse_ms": {str(k): round(v * 1000, 1) for k, v in sorted(dict(self.fuse_seconds).items())},
            "camera_interval_ms": None if (interval := self.camera_interval_s) is None else round(interval * 1000, 2),
            "journal_damage": self.journal_damage,
            "passes": self.passes if loops(self.source) else None,
            "max_passes": self.limits.max_source_passes if loops(self.source) else None,
            "reconnect": self._reconnect_status(state),
            "disk_bytes": self.disk_bytes(),
        }

    def _reconnect_status(self, state: str) -> dict[str, Any] | None:
        since = self._away_since
        if state != "reconnecting" or since is None:
            return None
        timeout = self.limits.reconnect_timeout_s
        return {"attempts": self.reconnect_attempts, "since": since, "gives_up_at": since + timeout}
