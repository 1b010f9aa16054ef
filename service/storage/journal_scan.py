"""Reading a session journal back: which acknowledged frames are intact, which are damaged, one frame at a time.

Each frames.jsonl record (``service.storage.frame_records``) names the byte range of its frame's MCAP chunk (and
message index) in depth.mcap, so a frame is read on its own: a damaged record or chunk (its CRC, its message index,
the frame's depth CRC) is skipped (and counted) and the intact frames after it are still read. Ranges holding a
bare Message record (journals written before chunks) are read too; such a journal is rewritten, chunked, before it
takes more frames. Journals written before records carried ranges are read in file order up to the first damage.
"""

from __future__ import annotations

import dataclasses
import logging
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from google.protobuf.message import DecodeError

from ingest import DepthFrame, IngestError
from ingest.frame_codecs import img_frame_message_class
from ingest.recording import DEPTH_STREAM, RecordingReader, depth_frame_from_message
from service.storage.frame_records import FRAMES_FILE, matches_record, read_frame_records, read_sealed_records
from service.storage.journal_mcap import MESSAGE_HEAD, message_record

logger = logging.getLogger("scanfuse.journal")
_MESSAGE_OPCODE = 0x05


@dataclass
class JournalScan:
    """What a journal on disk holds: the records of its intact frames (in order) and its damage.

    ``frames_end`` / ``mcap_end``: where the last intact frame ends in frames.jsonl / depth.mcap (what follows
    is a torn write or, in the MCAP, a summary); ``damaged``: acknowledged frames that cannot be read back
    (skipped); ``indexed``: records name their MCAP message (else the journal is read in file order).
    """

    folder: Path
    records: list[dict[str, Any]] = field(default_factory=list)
    damaged: int = 0
    indexed: bool = True
    frames_end: int = 0
    mcap_end: int = 0
    torn: bool = False  # a last write that never finished (not acknowledged) follows the last intact frame
    unchunked: bool = False  # frames stored as bare MCAP messages (written before the journal compressed)

    @property
    def needs_rewrite(self) -> bool:
        """Damage before intact frames, or a journal without message ranges or chunks: only a rewrite makes it
        whole (and compressed)."""
        return bool(self.damaged) or ((self.unchunked or not self.indexed) and bool(self.records))


def scan_journal(folder: Path) -> JournalScan:
    """Check every frame of the journal in ``folder`` against its record, one frame at a time (none kept).
    Never raises for damaged files: an unreadable journal has no intact frames, with a warning."""
    scan = JournalScan(folder)
    if not (folder / DEPTH_STREAM).is_file():
        return scan
    lines, damaged_lines, lines_end = read_sealed_records(folder)
    scan.torn = lines_end < (folder / FRAMES_FILE).stat().st_size if (folder / FRAMES_FILE).is_file() else False
    if any("mcap_offset" not in record for record, _ in lines):
        return _scan_in_file_order(folder)
    try:
        reader = _FrameReader(folder)
    except (IngestError, OSError) as exc:
        logger.warning("%s: the journal cannot be read (%s); none of its %d frames restored", folder, exc, len(lines))
        scan.damaged = len(lines) + damaged_lines
        return scan
    size = (folder / DEPTH_STREAM).stat().st_size
    with reader:
        for record, line_end in lines:
            end = record["mcap_offset"] + record["mcap_length"]
            if end > size:  # its message was never written whole: a torn write, never acknowledged
                scan.torn = True
                continue
            if not reader.intact(record):
                scan.damaged += 1
                continue
            scan.records.append(record)
            scan.frames_end, scan.mcap_end = line_end, end
        scan.unchunked = reader.unchunked
    scan.damaged += damaged_lines
    if scan.damaged:
        logger.warning(
            "%s: %d damaged frame record(s) skipped; %d intact frames read", folder, scan.damaged, len(scan.records)
        )
    return scan


def journal_frames(scan: JournalScan) -> Iterator[DepthFrame]:
    """The intact frames of a scanned journal, read from disk one at a time (the files opened now, so that a
    later rewrite that replaces them does not move the bytes under this reader)."""
    return (frame for frame, _stride in journal_entries(scan))


def journal_entries(scan: JournalScan) -> Iterator[tuple[DepthFrame, int | None]]:
    """(frame, stride) of the intact frames of a scanned journal (``journal_frames``); stride is the pixel
    stride the server fused the frame at when it shed load (None: the session's own)."""
    if not scan.records:
        return iter(())
    if not scan.indexed:
        return ((frame, None) for frame in _frames_in_file_order(scan.folder, len(scan.records)))
    try:
        reader = _FrameReader(scan.folder)
    except (IngestError, OSError) as exc:  # changed on disk since the scan: what cannot be read is not restored
        logger.warning("%s: the journal cannot be read (%s); none of its frames restored", scan.folder, exc)
        return iter(())
    return _frames_by_record(reader, list(scan.records))


def _frames_by_record(reader: _FrameReader, records: list[dict[str, Any]]) -> Iterator[tuple[DepthFrame, int | None]]:
    with reader:
        for record in records:
            frame = reader.frame(record)
            if frame is not None:
                stride = record.get("stride")
                yield frame, stride if isinstance(stride, int) and stride >= 1 else None


class _FrameReader:
    """Reads single frames of a journal's depth.mcap by their records' byte ranges."""

    def __init__(self, folder: Path) -> None:
        recording = RecordingReader(folder, use_poses=False)  # the journal's sensor, noise model and depth unit
        self.noise, self.sensor_id, self.unit_m = (
            recording.noise,
            recording.manifest.sensor_id,
            recording.manifest.depth_unit_m,
        )
        self._stream: IO[bytes] = (folder / DEPTH_STREAM).open("rb")
        self.unchunked = False  # an intact frame was a bare Message record, not a chunk

    def __enter__(self) -> _FrameReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stream.close()

    def intact(self, record: dict[str, Any]) -> bool:
        """Whether the frame ``record`` describes is intact (checked on its message's bytes, not decoded)."""
        return self._message(record) is not None

    def frame(self, record: dict[str, Any]) -> DepthFrame | None:
        """The frame ``record`` describes, or None when its message is damaged or is another frame."""
        message = self._message(record)
        if message is None:
            return None
        pose = record["pose"]
        try:
            frame = depth_frame_from_message(
                message,
                noise=self.noise,
                sensor_id=self.sensor_id,
                unit_m=self.unit_m,
                pose=None if pose is None else np.array(pose, dtype=np.float64).reshape(4, 4),
            )
        except (ValueError, IngestError):
            return None
        return dataclasses.replace(frame, timestamp=float(record["timestamp"]))

    def _message(self, record: dict[str, Any]) -> Any:
        """The decoded ImgFrame message of ``record`` when its bytes match the record's checksum, else None."""
        offset, length = record["mcap_offset"], record["mcap_length"]
        if not (isinstance(offset, int) and isinstance(length, int) and length > MESSAGE_HEAD.size):
            return None
        self._stream.seek(offset)
        stored = self._stream.read(length)
        data = message_record(stored) if len(stored) == length else None
        if data is None:
            return None
        length = len(data)
        opcode, body_length, _channel, sequence, _log, _publish = MESSAGE_HEAD.unpack_from(data)
        if opcode != _MESSAGE_OPCODE or body_length != length - 9 or sequence != record["seq"]:
            return None
        try:
            message = img_frame_message_class().FromString(data[MESSAGE_HEAD.size :])
            rows = [list(row.values) for row in message.transformation.sourceIntrinsicMatrix.arrays]
            K = np.array(rows, dtype=np.float64)
        except (DecodeError, ValueError):
            return None
        fb = message.fb
        if fb.stride != 2 * fb.width or len(message.data) != 2 * fb.width * fb.height or K.shape != (3, 3):
            return None
        crc = zlib.crc32(K.tobytes(), zlib.crc32(message.data))
        if zlib.crc32(str(int(message.sequenceNum)).encode(), crc) != record.get("depth_crc32"):
            return None
        self.unchunked = self.unchunked or stored[0] == _MESSAGE_OPCODE
        return message


def _scan_in_file_order(folder: Path) -> JournalScan:
    """A journal whose records do not name their messages: frames paired with records in file order, up to
    the first damage (which ends it there, with a warning)."""
    scan = JournalScan(folder, indexed=False)
    records = read_frame_records(folder)
    for index, _frame in enumerate(_frames_in_file_order(folder, len(records), records=records)):
        scan.records.append(records[index])
    return scan


def _frames_in_file_order(
    folder: Path, count: int, *, records: list[dict[str, Any]] | None = None
) -> Iterator[DepthFrame]:
    records = read_frame_records(folder) if records is None else records
    out = 0
    try:
        for frame in RecordingReader(folder, use_poses=False):  # poses come from frames.jsonl
            if out >= min(count, len(records)):
                break
            record = records[out]
            if not matches_record(frame, record):
                logger.warning(
                    "%s: frame %d (#%s) differs from its record in %s: damaged; kept the %d frames before it",
                    folder, out, frame.seq, FRAMES_FILE, out,
                )  # fmt: skip
                return
            pose = record["pose"]
            out += 1
            yield DepthFrame(
                **{
                    **frame.__dict__,
                    "pose": None if pose is None else np.array(pose, dtype=np.float64).reshape(4, 4),
                    "timestamp": float(record["timestamp"]),
                }
            )
    except (IngestError, OSError) as exc:
        logger.warning("%s: the recording ends in a torn or damaged write, kept %d frames (%s)", folder, out, exc)
