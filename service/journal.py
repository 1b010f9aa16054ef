"""Durable sessions: every accepted frame is on disk, in the recording format, before it is acknowledged.

A session folder ``<data_dir>/sessions/<id>/`` holds ``session.json`` (owner, source, fusion parameters,
state) and, for push sessions, a scanfuse recording (``ingest.recording``) that grows frame by frame:

- ``depth.mcap``: one DepthAI ``dai.proto.img_frame.ImgFrame`` message per frame (the schema DepthAI's own
  RecordMessage writes, taken from the installed depthai), unchunked, flushed and fsync'ed per frame;
- ``calibration.json`` and ``scanfuse-recording.json`` (sensor, noise model), written with the first frame;
- ``poses.txt`` (TUM format) for the frames that came with a pose, and ``frames.jsonl`` with each frame's
  pose (or null) and noise model, which a restore uses to rebuild the frames exactly.

A crash can leave the last write torn: restore keeps the frames present in both the MCAP and frames.jsonl
and drops the rest with a warning. Each frames.jsonl record carries a CRC-32 of itself and of its frame's depth,
intrinsics and sequence number, so damage anywhere ends the journal there (with a warning) instead of
restoring a wrong frame. The MCAP has no summary until the session is closed; the recording reader streams it
anyway.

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
import time
import zlib
from io import FileIO
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ingest import DepthFrame, IngestError
from ingest.frame_codecs import JOURNAL_UNIT_M, check_stamps, encode_img_frame_raw, img_frame_schema
from ingest.images import metres_to_depth_units
from ingest.recording import (
    CALIBRATION,
    DEPTH_STREAM,
    IMG_FRAME_SCHEMA,
    MANIFEST,
    POSES,
    Manifest,
    RecordingReader,
)
from ingest.trajectories import format_tum_trajectory

logger = logging.getLogger("scanfuse.journal")
SESSION_FILE = "session.json"
FRAMES_FILE = "frames.jsonl"


class JournalError(RuntimeError):
    """A frame could not be written to its session's journal; nothing of it was kept or counted."""


class JournalFull(JournalError):
    """The data disk, a quota or a file-size limit left no room for the frame (ENOSPC, EDQUOT, EFBIG)."""


_FULL = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
_REWRITE = ".rewrite"  # where a restored journal is rewritten before it replaces the old files


class _Sink:
    """The MCAP writer's output stream: bytes wait here until the journal commits them to the file."""

    def __init__(self, committed: int = 0) -> None:
        self.committed = committed
        self.pending = bytearray()

    def write(self, data: bytes) -> int:
        self.pending += data
        return len(data)

    def tell(self) -> int:
        return self.committed + len(self.pending)

    def take(self) -> bytes:
        data = bytes(self.pending)
        self.pending.clear()
        return data


class SessionJournal:
    """Appends frames to a session's recording; ``append`` returns once the frame is on disk.

    An append that fails (a full disk: JournalFull) is undone: the files are cut back to where they were, so
    the journal holds exactly the frames appended before and takes frames again once there is room.
    ``restored`` frames (a restart) are rewritten into fresh files first, beside the old ones, which they
    replace only once complete; without room for that the old files stay and the next append tries again.
    """

    def __init__(self, folder: Path, *, restored: list[DepthFrame] | None = None) -> None:
        self.folder = folder
        self.count = 0
        self._files: dict[str, FileIO] = {}
        self._sizes: dict[str, int] = {}
        self._sink = _Sink()
        self._writer: Any = None
        self._channel = 0
        self._committed: list[tuple[int, int]] = []  # (log time, seq) of every message in the MCAP
        self._manifest: Manifest | None = None
        self._broken = ""
        self._restored: list[DepthFrame] = list(restored or [])

    @property
    def pending_rewrite(self) -> bool:
        """Restored frames still wait to be rewritten (no room for it so far)."""
        return bool(self._restored)

    def append(self, frame: DepthFrame) -> None:
        """Write one frame durably (fsync). The first frame fixes the session's sensor: a later frame with
        another noise model or image size is refused with ValueError before anything is written, as is a
        timestamp or sequence number the MCAP cannot store (see :func:`check_stamps`).
        JournalFull when the disk has no room (nothing written), JournalError for other write failures."""
        check_stamps(frame)
        if self._broken:
            raise JournalError(self._broken)
        if self._restored:
            self.rewrite_restored()
        self._append(frame)

    def rewrite_restored(self) -> None:
        """Rewrite the restored frames into fresh files (in ``.rewrite/``) that then replace the old ones."""
        frames, final, staging = self._restored, self.folder, self.folder / _REWRITE
        if not frames:
            return
        shutil.rmtree(staging, ignore_errors=True)
        self.folder = staging
        try:
            for frame in frames:
                self._append(frame)
            for name in (CALIBRATION, MANIFEST, FRAMES_FILE, POSES, DEPTH_STREAM):  # any mix of old and new is valid
                os.replace(staging / name, final / name)
            _fsync_folder(final)
        except (JournalError, OSError) as exc:
            self._close_files()
            self._reset()
            shutil.rmtree(staging, ignore_errors=True)
            if isinstance(exc, JournalError):
                raise type(exc)(f"rewriting the {len(frames)} restored frames: {exc}") from None
            raise JournalError(f"{final}: cannot replace the journal with its rewrite: {exc}") from None
        finally:
            self.folder = final
        self._restored = []
        shutil.rmtree(staging, ignore_errors=True)

    def _append(self, frame: DepthFrame) -> None:
        if self._manifest is None:
            self._open(frame)
        elif self._manifest.noise != frame.noise.to_dict():
            raise ValueError(
                f"this session's sensor is {self._manifest.noise}; a frame with {frame.noise.to_dict()} "
                "belongs in another session"
            )
        if self._writer is None:
            raise JournalError(f"{self.folder}: the journal is closed")
        data, raw = encode_img_frame_raw(frame)
        stamp = round(frame.timestamp * 1e9)
        self._writer.add_message(self._channel, log_time=stamp, data=data, publish_time=stamp, sequence=frame.seq)
        pose = None if frame.pose is None else frame.pose.ravel().tolist()
        record = _sealed({"seq": int(frame.seq), "timestamp": float(frame.timestamp), "pose": pose,
                          "depth_crc32": _depth_crc(raw, frame.K, frame.seq)})  # fmt: skip
        poses = b""
        if self._sizes[POSES] == 0:
            poses += b"# timestamp tx ty tz qx qy qz qw  (camera to world, written by scanfuse serve)\n"
        if frame.pose is not None:
            poses += (format_tum_trajectory([frame.timestamp], [frame.pose]).splitlines()[1] + "\n").encode()
        try:
            self._commit({DEPTH_STREAM: self._sink.take(), FRAMES_FILE: (record + "\n").encode(), POSES: poses}, frame)
        except JournalError:
            if self.count == 0:  # not even the first frame is stored: start over with the next one
                self._close_files()
                self._reset()
            else:
                self._new_writer()
            raise
        self._committed.append((stamp, int(frame.seq)))
        self.count += 1

    def _commit(self, parts: dict[str, bytes], frame: DepthFrame) -> None:
        """Write and fsync ``parts`` (file name -> bytes), or cut every file back to its size before."""
        before = dict(self._sizes)
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        try:
            for name, data in parts.items():
                if limit != resource.RLIM_INFINITY and self._sizes[name] + len(data) > limit:
                    # refused here, not by the kernel: its SIGXFSZ would kill the server (DepthAI handles it)
                    raise OSError(errno.EFBIG, os.strerror(errno.EFBIG))
                _write_all(self._files[name], data)
                self._sizes[name] += len(data)
            for name, data in parts.items():
                if data:
                    os.fsync(self._files[name].fileno())
        except OSError as exc:
            self._roll_back(before)
            raise self._write_error(exc, sum(len(d) for d in parts.values()), f"frame #{frame.seq}") from None
        self._sink.committed = self._sizes[DEPTH_STREAM]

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
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            _write_atomic(self.folder / CALIBRATION, json.dumps(calibration.eepromToJson(), indent=4) + "\n")
            _write_atomic(self.folder / MANIFEST, manifest.to_json())
            for name in (DEPTH_STREAM, FRAMES_FILE, POSES):  # kept open for the session
                self._files[name] = open(self.folder / name, "wb", buffering=0)
                self._sizes[name] = 0
            _fsync_folder(self.folder)
        except OSError as exc:
            self._close_files()
            raise self._write_error(exc, 0, f"the first frame's files (frame #{frame.seq})") from None
        self._manifest = manifest
        self._new_writer()

    def _new_writer(self) -> None:
        """An MCAP writer whose counts and offsets match the file: after an undone write, its own state would not."""
        from mcap.writer import CompressionType, Writer

        self._sink = _Sink()
        writer = Writer(self._sink, use_chunking=False, compression=CompressionType.NONE)  # type: ignore[arg-type]
        writer.start(profile="protobuf", library="scanfuse")
        schema_id = writer.register_schema(name=IMG_FRAME_SCHEMA, encoding="protobuf", data=img_frame_schema().data)
        self._channel = writer.register_channel(topic="img_frame", message_encoding="protobuf", schema_id=schema_id)
        if self._committed:  # header, schema and channel are in the file already: only count the messages
            for stamp, seq in self._committed:
                writer.add_message(self._channel, log_time=stamp, data=b"", publish_time=stamp, sequence=seq)
            self._sink.pending.clear()
            self._sink.committed = self._sizes[DEPTH_STREAM]
        self._writer = writer

    def _close_files(self) -> None:
        for handle in self._files.values():
            try:
                handle.close()
            except OSError:
                pass
        self._files = {}

    def _reset(self) -> None:
        self._sizes, self._committed, self._writer, self._manifest, self.count = {}, [], None, None, 0

    def close(self) -> None:
        """Finish the MCAP (summary and footer) and close the files. Without room for the summary the MCAP
        is left without one (readers stream it anyway), with a warning."""
        if self._writer is not None and not self._broken:
            self._writer.finish()
            summary = self._sink.take()
            before = dict(self._sizes)
            try:
                _write_all(self._files[DEPTH_STREAM], summary)
                os.fsync(self._files[DEPTH_STREAM].fileno())
            except OSError as exc:
                self._roll_back(before)
                logger.warning("%s: the MCAP summary was not written (%s); its frames are kept", self.folder, exc)
        self._close_files()
        self._writer = None


def read_journal(folder: Path) -> list[DepthFrame]:
    """The frames of a session's recording, in order, up to the first damage: a torn or corrupt record in
    either file, or a frame that does not match its record, ends the journal there, with a warning. Never raises
    for damaged files (an unreadable session comes back empty, with a warning)."""
    if not (folder / DEPTH_STREAM).is_file():
        return []
    records = _read_records(folder)
    out: list[DepthFrame] = []
    extra = False
    try:
        for frame in RecordingReader(folder, use_poses=False):  # poses come from frames.jsonl
            if len(out) == len(records):
                extra = True
                break
            record = records[len(out)]
            if record.get("depth_crc32") is not None and record["depth_crc32"] != _depth_crc(
                metres_to_depth_units(frame.depth, metres_per_unit=JOURNAL_UNIT_M), frame.K, frame.seq
            ):
                logger.warning(
                    "%s: frame %d (#%s) differs from its record in %s: damaged; kept the %d frames before it",
                    folder, len(out), frame.seq, FRAMES_FILE, len(out),
                )  # fmt: skip
                return out
            pose = record["pose"]
            out.append(
                DepthFrame(
                    depth=frame.depth,
                    K=frame.K,
                    pose=None if pose is None else np.array(pose, dtype=np.float64).reshape(4, 4),
                    timestamp=float(record["timestamp"]),
                    seq=frame.seq,
                    sensor_id=frame.sensor_id,
                    noise=frame.noise,
                )
            )
    except (IngestError, OSError) as exc:
        logger.warning("%s: the recording ends in a torn or damaged write, kept %d frames (%s)", folder, len(out), exc)
        return out
    if extra or len(out) < len(records):
        logger.warning(
            "%s: %s frames in the MCAP than records in %s: keeping %d",
            folder, "more" if extra else "fewer", FRAMES_FILE, len(out),
        )  # fmt: skip
    return out


def _read_records(folder: Path) -> list[dict[str, Any]]:
    """The records of frames.jsonl up to the first torn, corrupt or unsealed one (warned)."""
    try:
        data = (folder / FRAMES_FILE).read_bytes()
    except OSError as exc:
        logger.warning("%s/%s: cannot read the frame records (%s)", folder, FRAMES_FILE, exc)
        return []
    records: list[dict[str, Any]] = []
    lines = data.split(b"\n")
    for number, line in enumerate(lines, start=1):
        if number == len(lines) and not line:
            break  # the end of the last complete line
        problem = "" if number < len(lines) else "no line end (a torn write)"
        record = None if problem else _record(line)
        if record is None:
            logger.warning(
                "%s/%s:%d: %s; kept the %d records before it",
                folder, FRAMES_FILE, number, problem or "a damaged record", len(records),
            )  # fmt: skip
            break
        sealed = "crc32" in record
        if records and sealed != ("crc32" in records[0]):
            logger.warning(
                "%s/%s:%d: a damaged record; kept the %d before it", folder, FRAMES_FILE, number, len(records)
            )
            break
        records.append(record)
    return records


def _record(line: bytes) -> dict[str, Any] | None:
    """One frames.jsonl record, or None when it is not one (damaged, or its checksum does not match)."""
    try:
        record = json.loads(line.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return None
    if not isinstance(record, dict):
        return None
    check = record.get("crc32")
    if check is not None:
        body = {k: v for k, v in record.items() if k != "crc32"}
        if check != zlib.crc32(json.dumps(body, sort_keys=True).encode()):
            return None
    pose, stamp = record.get("pose"), record.get("timestamp")
    if not isinstance(record.get("seq"), int) or isinstance(stamp, bool) or not isinstance(stamp, (int, float)):
        return None
    if pose is not None and not (
        isinstance(pose, list) and len(pose) == 16 and all(isinstance(v, (int, float)) for v in pose)
    ):
        return None
    return record


def compact_journal(folder: Path, frames: list[DepthFrame]) -> SessionJournal:
    """A journal in ``folder`` holding exactly ``frames`` (after a restore), ready for appends: the frames are
    rewritten beside the old files, which they replace once complete (a crash meanwhile keeps the old ones).
    Without room for the rewrite the old files stay and the journal tries again at its next append."""
    journal = SessionJournal(folder, restored=frames)
    try:
        journal.rewrite_restored()
    except JournalError as exc:
        logger.warning("%s: the restored journal is not rewritten yet: %s", folder, exc)
    return journal


def save_session(folder: Path, data: dict[str, Any]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    _write_atomic(folder / SESSION_FILE, json.dumps({**data, "saved": time.time()}, indent=2) + "\n")


def load_sessions(root: Path) -> list[tuple[Path, dict[str, Any]]]:
    """(folder, session.json) of every saved session under ``root``; unreadable ones are skipped with a warning."""
    out = []
    for path in sorted(root.glob(f"*/{SESSION_FILE}")):
        try:
            out.append((path.parent, json.loads(path.read_text())))
        except (OSError, json.JSONDecodeError) as exc:
            logger.warning("%s: cannot restore this session: %s", path, exc)
    return out


def remove_session(folder: Path) -> None:
    shutil.rmtree(folder, ignore_errors=True)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)  # a full disk must not keep the half-written copy
        raise


def _write_all(handle: FileIO, data: bytes) -> None:
    """Write all of ``data`` (a raw file writes what fits and reports the rest as an OSError)."""
    view = memoryview(data)
    while view:
        written = handle.write(view)
        if not written:
            raise OSError(errno.EIO, "the file took no bytes")
        view = view[written:]


def _fsync_folder(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _depth_crc(raw: NDArray[np.uint16], K: NDArray[np.float64], seq: int) -> int:
    """Checksum of what a frame's MCAP message holds that restores it: depth codes, intrinsics, sequence number."""
    crc = zlib.crc32(np.ascontiguousarray(raw, dtype=np.uint16).tobytes())
    crc = zlib.crc32(np.ascontiguousarray(K, dtype=np.float64).tobytes(), crc)
    return zlib.crc32(str(int(seq)).encode(), crc)


def _sealed(record: dict[str, Any]) -> str:
    """A frames.jsonl line: the record with the CRC-32 of its own JSON, so damage to it is seen."""
    body = json.dumps(record, sort_keys=True)
    return json.dumps({**record, "crc32": zlib.crc32(body.encode())}, sort_keys=True)
