"""A push session's journal: every accepted frame is on disk, in the recording format, before it is acknowledged.

A session folder ``<data_dir>/sessions/<id>/`` holds ``session.json`` (``service.storage.records``) and, for
push sessions, a scanfuse recording (``ingest.recording``) that grows frame by frame:

- ``depth.mcap``: one DepthAI ``dai.proto.img_frame.ImgFrame`` message per frame (the schema DepthAI's own
  RecordMessage writes, taken from the installed depthai), each in its own LZ4-compressed MCAP chunk
  (``service.storage.journal_mcap``; DepthAI's ReplayMessage reads it), fsync'ed per commit: a frame alone, or
  the frames that arrived together, written one after the other and then fsync'ed once per file (group commit);
- ``calibration.json`` and ``scanfuse-recording.json`` (sensor, noise model), written with the first frame;
- ``poses.txt`` (TUM format) for the frames that came with a pose, and ``frames.jsonl`` with each frame's
  pose (or null), which a restore uses to rebuild the frames exactly (``service.storage.frame_records``).

Each frames.jsonl record carries a CRC-32 of itself and of its frame's depth, intrinsics and sequence number,
and the byte range of its frame's MCAP chunk (with its message index), so each frame is read back on its own
(``service.storage.journal_scan``): a damaged frame is skipped (and reported), never restored wrong, and the
intact frames after it still come back. A restart continues the journal in place (start cost grows with the
damage, not the data): a torn last write is cut off, a damaged journal rewritten; what either replaces or cuts
is kept in ``quarantine/`` beside it first, so no acknowledged byte is ever deleted. A stop finishes the MCAP
(summary and footer); until then the recording reader ends it at its last whole record.

A write that fails (ENOSPC, EDQUOT, EFBIG: ``JournalFull``; other errors: ``JournalError``) is undone, the
files cut back to their size before it, so the journal still holds exactly the frames acknowledged before.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import resource
import shutil
from io import FileIO
from pathlib import Path

import numpy as np
from mcap.records import ChunkIndex

from ingest import DepthFrame
from ingest.frame_codecs import check_stamps, encode_img_frame_raw
from ingest.recording import CALIBRATION, DEPTH_STREAM, MANIFEST, POSES, Manifest
from ingest.trajectories import format_tum_trajectory
from service.storage.files import fsync_folder, make_folder, write_all, write_atomic
from service.storage.frame_records import FRAMES_FILE, frame_record_line, read_sealed_records
from service.storage.journal_mcap import (
    MCAP_MAGIC,
    chunk_index_at,
    frame_chunk,
    journal_preamble,
    journal_summary,
)
from service.storage.journal_scan import JournalScan, journal_entries, journal_frames, scan_journal

logger = logging.getLogger("scanfuse.journal")


class JournalError(RuntimeError):
    """A frame could not be written to its session's journal; nothing of it was kept or counted."""


class JournalFull(JournalError):
    """The data disk, a quota or a file-size limit left no room for the frame (ENOSPC, EDQUOT, EFBIG)."""


_FULL = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
_REWRITE = ".rewrite"  # where a damaged journal is rewritten before it replaces the old files
QUARANTINE = "quarantine"  # beside the journal: the files a repair replaced and the torn tails it cut, never deleted


class SessionJournal:
    """Appends frames to a session's recording; ``append`` returns once the frame is on disk.

    Group commit: ``write`` puts a frame in the files without waiting for the disk, ``sync`` makes every frame
    written since the last sync durable with one fsync per file (``commits`` counts them). ``append`` is both.
    A write that fails (a full disk: JournalFull) is undone: the files are cut back to where they were before
    that frame, so the journal holds exactly the frames written before and takes frames again once there is
    room. A sync that fails undoes every frame written since the last sync.
    ``restored`` frames (a restart) are rewritten into fresh files first, beside the old ones, which they
    replace only once complete; without room for that the old files stay and the next append tries again.
    """

    def __init__(self, folder: Path, *, existing: JournalScan | None = None) -> None:
        self.folder = folder
        self.count = 0
        self._files: dict[str, FileIO] = {}
        self._sizes: dict[str, int] = {}
        self._writing = False  # open for appends (after the first frame's files, until close)
        self._chunks: list[ChunkIndex] = []  # the summary's index of every frame's chunk in the MCAP
        self._manifest: Manifest | None = None
        self._broken = ""
        keep = existing is not None and (existing.records or existing.damaged or existing.torn)
        self._existing = existing if keep else None
        self._fixed_bytes = _disk_bytes(folder) if keep else 0  # calibration and manifest (all files, until resumed)
        self.quarantine: Path | None = None  # where the last repair put the files it replaced
        self.commits = 0  # syncs that made frames durable (one fsync per file written)
        self._synced_sizes: dict[str, int] = {}  # the files' sizes at the last sync: what a failed sync goes back to
        self._synced_count = 0
        self._unsynced: set[str] = set()  # files written since the last sync

    @property
    def size_bytes(self) -> int:
        """Bytes of this journal's files on disk now (depth.mcap, frames.jsonl, poses.txt, calibration, manifest;
        not what a repair moved to ``quarantine/``), kept as the files grow: no directory walk."""
        return self._fixed_bytes + sum(self._sizes.values())

    @property
    def pending_rewrite(self) -> bool:
        """The journal on disk still waits to be taken over (no room to repair it so far)."""
        return self._existing is not None

    def append(self, frame: DepthFrame, *, stride: int | None = None) -> None:
        """Write one frame durably: ``write`` then ``sync``."""
        self.write(frame, stride=stride)
        self.sync()

    def write(self, frame: DepthFrame, *, stride: int | None = None) -> None:
        """Write one frame after the frames before it; it is durable once ``sync`` returns. The first frame fixes
        the session's sensor: a later frame with another noise model is refused with ValueError before anything
        is written, as is a timestamp or sequence number the MCAP cannot store (see :func:`check_stamps`).
        ``stride``: the pixel stride the frame will be fused at, when the server chose it (kept in its record).
        JournalFull when the disk has no room, JournalError for other write failures: nothing of this frame is
        then kept, the frames written before it are."""
        check_stamps(frame)
        if self._broken:
            raise JournalError(self._broken)
        if self._existing is not None:
            self.take_over()
        self._append(frame, stride)

    def sync(self) -> None:
        """Make the frames written since the last sync durable: one fsync per file they touched. JournalError
        (JournalFull for ENOSPC, EDQUOT, EFBIG) when the disk refuses: every one of them is then undone."""
        if not self._unsynced:
            return
        try:
            for name in sorted(self._unsynced):
                os.fsync(self._files[name].fileno())
        except OSError as exc:
            frames = self.count - self._synced_count
            size = sum(self._sizes.values()) - sum(self._synced_sizes.get(name, 0) for name in self._sizes)
            self._roll_back({name: self._synced_sizes.get(name, 0) for name in self._sizes})
            del self._chunks[self._synced_count :]
            self.count, self._unsynced = self._synced_count, set()
            if self.count == 0:  # not even the first frame is stored: start over with the next one
                self._close_files()
                self._reset()
            raise self._write_error(exc, size, f"the last {frames} frames") from None
        self._mark_synced()
        self.commits += 1

    def _mark_synced(self) -> None:
        self._synced_sizes, self._synced_count, self._unsynced = dict(self._sizes), self.count, set()

    def take_over(self) -> None:
        """Continue the journal found on disk: a damaged one is rewritten first (its intact frames, one at a
        time, into ``.rewrite/``; the old files kept in ``quarantine/`` before the new ones replace them); an intact
        one only loses what follows its last intact frame (a torn write, kept in ``quarantine/``, or a summary)."""
        scan = self._existing
        if scan is None:
            return
        try:
            if not scan.records:  # nothing intact to continue: the files go to quarantine/ whole, a new journal starts
                self.quarantine = _keep(self.folder, _names(self.folder), move=True)
                self._existing, self._fixed_bytes = None, 0
                return
            if scan.needs_rewrite:
                self._rewrite(scan)
            else:
                self._trim(scan)
            self._resume()
        except OSError as exc:
            self._close_files()
            self._reset()
            self._fixed_bytes = _disk_bytes(self.folder)
            raise self._write_error(exc, 0, f"the {len(scan.records)} journaled frames' repair") from None
        self._existing = None

    def _rewrite(self, scan: JournalScan) -> None:
        final, staging = self.folder, self.folder / _REWRITE
        shutil.rmtree(staging, ignore_errors=True)
        rewrite = SessionJournal(staging)
        try:
            for frame, stride in journal_entries(scan):
                rewrite.write(frame, stride=stride)
            rewrite.sync()
        except JournalError:
            rewrite._close_files()
            shutil.rmtree(staging, ignore_errors=True)
            raise
        rewrite._close_files()
        names = _names(final)
        self.quarantine = _keep(final, names)
        for name in names:  # any mix of old and new is valid: both are whole journals
            os.replace(staging / name, final / name)
        fsync_folder(final)
        shutil.rmtree(staging, ignore_errors=True)
        why = "damaged" if scan.damaged else "uncompressed (written before the journal compressed)"
        logger.warning("%s: the %s journal was rewritten; the old files are kept in %s", final, why, self.quarantine)

    def _trim(self, scan: JournalScan) -> None:
        """Cut depth.mcap and frames.jsonl after the last intact frame (what is cut is kept, unless it is only
        the MCAP's summary)."""
        cuts = {DEPTH_STREAM: scan.mcap_end, FRAMES_FILE: scan.frames_end}
        tails = {}
        for name, end in cuts.items():
            with open(self.folder / name, "rb") as handle:
                handle.seek(end)
                tails[name] = handle.read()
        summary = tails[DEPTH_STREAM][:1] == b"\x0f" and tails[DEPTH_STREAM].endswith(MCAP_MAGIC)  # DataEnd ... magic
        if tails[FRAMES_FILE] or (tails[DEPTH_STREAM] and not summary):
            self.quarantine = _keep(self.folder, [], tails={f"{n}.tail": t for n, t in tails.items() if t})
        for name, end in cuts.items():
            with open(self.folder / name, "r+b") as handle:
                handle.truncate(end)
                os.fsync(handle.fileno())
        records = scan.records
        poses = [r for r in records if r["pose"] is not None]
        text = format_tum_trajectory([r["timestamp"] for r in poses], [np.reshape(r["pose"], (4, 4)) for r in poses])
        header = "# timestamp tx ty tz qx qy qz qw  (camera to world, written by scanfuse serve)\n"
        write_atomic(self.folder / POSES, header + "".join(line + "\n" for line in text.splitlines()[1:]))

    def _resume(self) -> None:
        """Open the (intact) journal on disk for appends after its last frame."""
        records = [record for record, _ in read_sealed_records(self.folder)[0]]
        self._manifest = Manifest.from_json((self.folder / MANIFEST).read_text(), str(self.folder / MANIFEST))
        for name in (DEPTH_STREAM, FRAMES_FILE, POSES):
            self._files[name] = open(self.folder / name, "r+b", buffering=0)
            self._sizes[name] = self._files[name].seek(0, os.SEEK_END)
        self._fixed_bytes = sum((self.folder / name).stat().st_size for name in (CALIBRATION, MANIFEST))
        fd = self._files[DEPTH_STREAM].fileno()
        self._chunks = [chunk_index_at(fd, offset=r["mcap_offset"], length=r["mcap_length"]) for r in records]
        self.count = len(records)
        self._writing = True
        self._mark_synced()

    def _append(self, frame: DepthFrame, stride: int | None = None) -> None:
        if self._manifest is None:
            self._open(frame)
        elif self._manifest.noise != frame.noise.to_dict():
            raise ValueError(
                f"this session's sensor is {self._manifest.noise}; a frame with {frame.noise.to_dict()} "
                "belongs in another session"
            )
        if not self._writing:
            raise JournalError(f"{self.folder}: the journal is closed")
        data, raw = encode_img_frame_raw(frame)
        stamp = round(frame.timestamp * 1e9)
        head = journal_preamble() if self._sizes[DEPTH_STREAM] == 0 else b""  # magic, header, schema, channel
        offset = self._sizes[DEPTH_STREAM] + len(head)
        chunk, index = frame_chunk(data, log_time=stamp, sequence=frame.seq, offset=offset)
        record = frame_record_line(frame, raw, mcap_offset=offset, mcap_length=len(chunk), stride=stride)
        poses = b""
        if self._sizes[POSES] == 0:
            poses += b"# timestamp tx ty tz qx qy qz qw  (camera to world, written by scanfuse serve)\n"
        if frame.pose is not None:
            poses += (format_tum_trajectory([frame.timestamp], [frame.pose]).splitlines()[1] + "\n").encode()
        try:
            self._write_parts({DEPTH_STREAM: head + chunk, FRAMES_FILE: record, POSES: poses}, frame)
        except JournalError:
            if self.count == 0:  # not even the first frame is stored: start over with the next one
                self._close_files()
                self._reset()
            raise
        self._chunks.append(index)
        self.count += 1

    def _write_parts(self, parts: dict[str, bytes], frame: DepthFrame) -> None:
        """Write ``parts`` (file name -> bytes) for the next sync, or cut every file back to its size before."""
        before = dict(self._sizes)
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        try:
            for name, data in parts.items():
                if limit != resource.RLIM_INFINITY and self._sizes[name] + len(data) > limit:
                    # refused here, not by the kernel: its SIGXFSZ would kill the server (DepthAI handles it)
                    raise OSError(errno.EFBIG, os.strerror(errno.EFBIG))
                write_all(self._files[name], data)
                self._sizes[name] += len(data)
                if data:
                    self._unsynced.add(name)
        except OSError as exc:
            self._roll_back(before)
            raise self._write_error(exc, sum(len(d) for d in parts.values()), f"frame #{frame.seq}") from None

    def _roll_back(self, sizes: dict[str, int]) -> None:
        try:
            for name, size in sizes.items():
                handle = self._files[name]
                os.ftruncate(handle.fileno(), size)
                handle.seek(size)
                os.fsync(handle.fileno())
        except OSError as exc:
            self._broken = (
                f"{self.folder}: a failed write could not be undone ({exc}); this session's journal takes no more "
                "frames (the frames stored before are kept and come back after a restart)"
            )
            logger.error("%s", self._broken)
        self._sizes = dict(sizes)

    def _write_error(self, exc: OSError, size: int, what: str) -> JournalError:
        reason = exc.strerror or str(exc)
        if exc.errno not in _FULL:
            return JournalError(f"{self.folder}: could not write {what} ({size} bytes): {reason}; it was not stored")
        try:
            stat = os.statvfs(self.folder)
            free = f"{stat.f_bavail * stat.f_frsize} bytes free there"
        except OSError:
            free = "free space unknown"
        limit = " or the file-size limit" if exc.errno == errno.EFBIG else ""
        return JournalFull(
            f"insufficient storage: {what} ({size} bytes) could not be written to the data directory's disk at "
            f"{self.folder} ({reason}; {free}). Nothing of it was stored; free space on that disk{limit} and "
            "send it again"
        )

    def _open(self, frame: DepthFrame) -> None:
        from ingest.depthai_io import calibration_for_intrinsics

        height, width = frame.shape
        calibration = calibration_for_intrinsics(K=frame.K, width=width, height=height, board=frame.sensor_id)
        manifest = Manifest(
            sensor_id=frame.sensor_id, noise=frame.noise.to_dict(), provenance="pushed to scanfuse serve"
        )
        texts = {CALIBRATION: json.dumps(calibration.eepromToJson(), indent=4) + "\n", MANIFEST: manifest.to_json()}
        try:
            make_folder(self.folder)
            for name, text in texts.items():
                write_atomic(self.folder / name, text)
            for name in (DEPTH_STREAM, FRAMES_FILE, POSES):  # kept open for the session
                self._files[name] = open(self.folder / name, "wb", buffering=0)
                self._sizes[name] = 0
            fsync_folder(self.folder)
        except OSError as exc:
            self._close_files()
            raise self._write_error(exc, 0, f"the first frame's files (frame #{frame.seq})") from None
        self._manifest, self._writing = manifest, True
        self._fixed_bytes = sum(len(text.encode()) for text in texts.values())

    def _close_files(self) -> None:
        for handle in self._files.values():
            try:
                handle.close()
            except OSError:
                pass
        self._files = {}

    def _reset(self) -> None:
        self._sizes, self._chunks, self._writing, self._manifest, self.count = {}, [], False, None, 0
        self._fixed_bytes = 0
        self._mark_synced()

    def close(self) -> None:
        """Finish the MCAP (summary and footer) and close the files. Without room for the summary the MCAP
        is left without one (readers stream it anyway), with a warning. Frames written and not yet synced are
        synced first (or undone, as ``sync`` does)."""
        if self._writing and self._unsynced and not self._broken:
            try:
                self.sync()
            except JournalError as exc:
                logger.warning("%s: %s", self.folder, exc)
        if self._writing and self._chunks and not self._broken:
            summary = journal_summary(self._chunks, data_end=self._sizes[DEPTH_STREAM])
            before = dict(self._sizes)
            try:
                write_all(self._files[DEPTH_STREAM], summary)
                self._sizes[DEPTH_STREAM] += len(summary)
                os.fsync(self._files[DEPTH_STREAM].fileno())
            except OSError as exc:
                self._roll_back(before)
                logger.warning("%s: the MCAP summary was not written (%s); its frames are kept", self.folder, exc)
        self._close_files()
        self._writing = False


def read_journal(folder: Path) -> list[DepthFrame]:
    """The intact frames of a session's recording, in order, past damaged ones (skipped, with a warning).
    Never raises for damaged files (an unreadable session comes back empty, with a warning)."""
    return list(journal_frames(scan_journal(folder)))


def _disk_bytes(folder: Path) -> int:
    """Bytes of the journal's files present in ``folder`` (once, when a journal is found on disk)."""
    return sum((folder / name).stat().st_size for name in _names(folder))


def _names(folder: Path) -> list[str]:
    """The journal's files present in ``folder``."""
    return [name for name in (CALIBRATION, MANIFEST, FRAMES_FILE, POSES, DEPTH_STREAM) if (folder / name).exists()]


def _keep(folder: Path, names: list[str], *, tails: dict[str, bytes] | None = None, move: bool = False) -> Path:
    """A new ``quarantine/<n>/`` beside the journal holding ``names`` (hard links to the files as they are now, or
    the files themselves with ``move``) and ``tails`` (name -> bytes), made durable before anything of the journal
    is replaced or cut."""
    root = folder / QUARANTINE
    make_folder(root)
    number = 1 + max((int(p.name) for p in root.iterdir() if p.name.isdigit()), default=0)
    target = root / str(number)
    target.mkdir()
    for name in names:
        (os.rename if move else os.link)(folder / name, target / name)
    for name, data in (tails or {}).items():
        write_atomic(target / name, data)
    fsync_folder(target)
    fsync_folder(root)
    if move:
        fsync_folder(folder)
    return target
