"""All scan sessions of the server, by id and station; with a data dir, saved and brought back after a restart."""

from __future__ import annotations

import itertools
import logging
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ingest import Frame, IngestError
from service.pipeline import ScanSession
from service.registry import StationRegistry
from service.sessions.limits import SessionLimits, StationLoad
from service.sessions.session import Session, SessionNotFound
from service.sessions.sources import SourcePasses
from service.settings import PlannerSettings
from service.storage.journal import JournalError, SessionJournal
from service.storage.journal_scan import JournalScan, journal_entries, scan_journal
from service.storage.records import discard_folder, empty_trash, load_sessions

REPLAYABLE = ("recording", "dataset", "synthetic")  # sources that give the same frames when opened again
logger = logging.getLogger("scanfuse.sessions")


class SessionManager(StationRegistry[Session]):
    """All sessions of the server, by id; each visible only to the station that created it (``get``, ``list``).

    With a ``data_dir``, sessions are saved under ``data_dir/sessions/<id>/`` and pushed frames journaled
    before they are acknowledged; ``restore()`` brings every saved session back to the same fused state.
    """

    def __init__(
        self,
        *,
        queue_size: int,
        region_options: dict[str, Any],
        points_options: dict[str, Any],
        data_dir: Path | None = None,
        limits: SessionLimits | None = None,
        kernel_sigma_cells: float | None = None,
        tracking_options: dict[str, Any] | None = None,
        planner_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(SessionNotFound)
        self.planner_options = {**PlannerSettings().model_dump(), **(planner_options or {})}
        self.kernel_sigma_cells = kernel_sigma_cells
        self.tracking_options = dict(tracking_options or {})
        self.queue_size = queue_size
        self.limits = limits or SessionLimits()
        self.load = StationLoad(self.limits.station_queued_frame_bytes)
        self.region_options = region_options
        self.points_options = points_options
        self.root = None if data_dir is None else data_dir / "sessions"
        self.trash = None if data_dir is None else data_dir / "trash"  # deleted session folders on their way out
        # (station, voxel size) -> the fusion times of its last push session (``Session.fuse_seconds``, live)
        self._fuse_seconds: dict[tuple[str, float], dict[int, float]] = {}

    def create(
        self,
        *,
        station: str,
        source: dict[str, Any],
        voxel_size: float,
        fidelity: bool,
        persist: bool = True,
        session_id: str | None = None,
        restored: JournalScan | None = None,
        replay_frames: int | None = None,
        stopped: bool = False,
        passes: int = 0,
        failed: str | None = None,
    ) -> Session:
        """Start a session; ``source`` is {"kind": "push"} or open_source's kind and options. ``restored``: a push
        session's journal on disk (its frames read from there, one at a time); ``replay_frames``: a stopped source
        session's frames read; ``stopped``: a restored session its station had stopped (a push session fuses its
        frames, takes no more); ``passes``: what a looping recording had read before (its bound counts them);
        ``failed``: a restored session that had failed, and why (it is rebuilt, then failed again)."""
        kind = source.get("kind")
        frames: Iterable[Frame] | None = None
        source_passes = None
        if kind != "push":
            most = self.limits.max_source_passes
            left = most if replay_frames is not None else max(1, most - passes)
            frames = source_passes = SourcePasses(source, passes=left)  # errors here are the client's
            if source.get("max_frames") is not None:
                frames = itertools.islice(frames, int(source["max_frames"]))
            if replay_frames is not None:
                frames = itertools.islice(frames, replay_frames)
        session = Session(
            id=session_id or uuid.uuid4().hex[:12],
            station=station,
            source=dict(source),
            scan=ScanSession(
                voxel_size=voxel_size,
                fidelity=fidelity,
                points_options=self.points_options,
                kernel_sigma_cells=self.kernel_sigma_cells,
                tracking_options=self.tracking_options,
                record_poses=False,
                seen_voxel_cells=int(self.planner_options["seen_voxel_cells"]),
                no_return_range_m=float(self.planner_options["no_return_range_m"]),
            ),
            queue_size=self.queue_size,
            region_options=self.region_options,
            planner_options=self.planner_options,
            parameters={"voxel_size": voxel_size, "fidelity": fidelity},
            replay_frames=replay_frames,
            limits=self.limits,
            load=self.load,
            station_disk_bytes=lambda: sum(s.disk_bytes() for s in self.list(station=station)),
            passes=passes,
            failed_before=failed,
            fuse_seconds=dict(self._fuse_seconds.get((station, voxel_size), {})) if kind == "push" else {},
        )
        if kind == "push":
            self._fuse_seconds[(station, voxel_size)] = session.fuse_seconds
        if source_passes is not None and replay_frames is None:  # a replay only rebuilds: its passes are counted
            source_passes.on_pass = session.pass_read
        if stopped:  # before the first save, so that no crash ever finds "running" on disk
            session.stop()
        # read from disk as they are fused; the files are opened now, before a repair replaces them
        restored_frames = journal_entries(restored) if restored is not None else None
        if persist and self.root is not None:
            session.folder = self.root / session.id
            session.save()
            if kind == "push" and not stopped:  # a stopped one's recording is finished: it takes no frames
                session.journal = self._continue_journal(session.folder, restored, session)
        if restored is not None and (restored.damaged or restored.torn):
            quarantine = None if session.journal is None else session.journal.quarantine
            session.journal_damage = {
                "damaged_frames": restored.damaged,
                "torn_write": restored.torn,
                "quarantine": None if quarantine is None else str(quarantine),
            }
        self._add(session)
        session.start(frames, restored=restored_frames, restored_count=0 if restored is None else len(restored.records))
        return session

    @staticmethod
    def _continue_journal(folder: Path, scan: JournalScan | None, session: Session) -> SessionJournal:
        """The session's journal in ``folder``, continuing what is on disk (repaired first when damaged)."""
        journal = SessionJournal(folder, existing=scan)
        try:
            journal.take_over()
        except JournalError as exc:  # no room to repair it yet: the next push tries again
            logger.warning("%s: the restored journal is not repaired yet: %s", folder, exc)
            session.error = "the restored journal awaits room on the data disk to be repaired"
        return journal

    def restore(self) -> list[Session]:
        """Bring back every saved session: push sessions replay their journal; stopped sessions of a replayable
        source (recording, dataset, synthetic) fuse again the frames they had read; others restart."""
        if self.root is None or self.trash is None:
            return []
        empty_trash(self.trash)
        restored = []
        for folder, data in load_sessions(self.root):
            try:
                source = data["source"]
                frames = scan_journal(folder) if source.get("kind") == "push" else None  # never raises on damage
                ended = data.get("state") in ("stopped", "stopping", "failed")
                replay = data.get("frames_read") if ended else None
                if source.get("kind") not in REPLAYABLE or not (isinstance(replay, int) and replay >= 0):
                    replay = None
                failed = str(data.get("error") or "failed") if data.get("state") == "failed" else None
                session = self.create(
                    station=data["station"],
                    source=source,
                    voxel_size=float(data["voxel_size"]),
                    fidelity=bool(data["fidelity"]),
                    session_id=data["id"],
                    restored=frames,
                    replay_frames=replay,
                    stopped=ended and replay is None,
                    passes=int(data.get("passes", 0)),
                    failed=failed,
                )
            except (IngestError, ValueError, KeyError, TypeError, AttributeError, OSError) as exc:
                # a damaged session.json or an unusable source: the other sessions still come back
                logger.warning("%s: cannot restore this session: %s: %s", folder, type(exc).__name__, exc)
                continue
            restored.append(session)
        return restored

    def stop(self, session_id: str, *, station: str) -> Session:
        session = self.get(session_id, station=station)
        session.stop()
        session.save()
        return session

    def delete(self, session_id: str, *, station: str) -> None:
        session = self.get(session_id, station=station)
        session.stop()
        session.state = "deleted"
        self._remove(session_id)
        session.wait(5.0)
        session.close_journal()
        folder = session.forget_folder()  # before its worker (if still busy) records its end
        if folder is not None and self.trash is not None:
            discard_folder(folder, self.trash)

    def close(self) -> None:
        """Clean shutdown: stop the workers (queued frames are fused), finish the journals."""
        for session in self.all():
            state = session.state
            session.stop()
            session.wait(10.0)
            session.close_journal()
            session.state = state  # a running session comes back running after a restart
            session.save()
