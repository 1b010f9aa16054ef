"""The journal's ``frames.jsonl``: one sealed JSON line per frame, saying what its MCAP message does not.

A record holds the frame's sequence number, timestamp and pose (16 numbers, row-major camera to world, or null),
the pixel stride it is fused at when the server chose a coarser one than the session's (load shedding: a restore
fuses it the same way, so that the cloud comes back as it was),
the CRC-32 of what its MCAP message holds (depth codes, intrinsics, sequence number) and the CRC-32 of its own
JSON, so that damage to either file is seen instead of restoring a wrong frame.
"""

from __future__ import annotations

import json
import logging
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ingest import DepthFrame
from ingest.frame_codecs import JOURNAL_UNIT_M
from ingest.images import metres_to_depth_units

logger = logging.getLogger("scanfuse.journal")
FRAMES_FILE = "frames.jsonl"


def frame_record_line(
    frame: DepthFrame, raw: NDArray[np.uint16], *, mcap_offset: int, mcap_length: int, stride: int | None = None
) -> bytes:
    """The frames.jsonl line of ``frame``, whose depth codes in the MCAP are ``raw`` (height, width) and whose
    MCAP chunk and message index (or, in journals written before chunks, bare Message record) are the
    ``mcap_length`` bytes at ``mcap_offset`` of depth.mcap (so that each frame is read on its own, past damage to
    others). ``stride``: the pixel stride the frame is fused at, when not the session's own."""
    pose = None if frame.pose is None else frame.pose.ravel().tolist()
    record = {
        "seq": int(frame.seq),
        "timestamp": float(frame.timestamp),
        "pose": pose,
        "depth_crc32": depth_crc(raw, frame.K, frame.seq),
        "mcap_offset": int(mcap_offset),
        "mcap_length": int(mcap_length),
    }
    if stride is not None:
        record["stride"] = int(stride)
    body = json.dumps(record, sort_keys=True)
    return (json.dumps({**record, "crc32": zlib.crc32(body.encode())}, sort_keys=True) + "\n").encode()


def depth_crc(raw: NDArray[np.uint16], K: NDArray[np.float64], seq: int) -> int:
    """Checksum of what a frame's MCAP message holds that restores it: depth codes, intrinsics, sequence number."""
    crc = zlib.crc32(np.ascontiguousarray(raw, dtype=np.uint16).tobytes())
    crc = zlib.crc32(np.ascontiguousarray(K, dtype=np.float64).tobytes(), crc)
    return zlib.crc32(str(int(seq)).encode(), crc)


def matches_record(frame: DepthFrame, record: dict[str, Any]) -> bool:
    """Whether a frame read back from the MCAP is the one its record describes (records without the checksum,
    written before there was one, match any frame)."""
    expected = record.get("depth_crc32")
    if expected is None:
        return True
    return bool(
        expected == depth_crc(metres_to_depth_units(frame.depth, metres_per_unit=JOURNAL_UNIT_M), frame.K, frame.seq)
    )


def read_frame_records(folder: Path) -> list[dict[str, Any]]:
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
        record = None if problem else _parse_record(line)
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


def read_sealed_records(folder: Path) -> tuple[list[tuple[dict[str, Any], int]], int, int]:
    """Every intact record of frames.jsonl with the byte offset where its line ends, past damaged lines:
    (records, damaged lines, byte offset where the intact lines end, before a torn last line)."""
    try:
        data = (folder / FRAMES_FILE).read_bytes()
    except OSError:
        return [], 0, 0
    records: list[tuple[dict[str, Any], int]] = []
    damaged, start = 0, 0
    while (end := data.find(b"\n", start)) >= 0:
        record = _parse_record(data[start:end])
        if record is None or "crc32" not in record:
            damaged += 1
        else:
            records.append((record, end + 1))
        start = end + 1
    return records, damaged, start


def _parse_record(line: bytes) -> dict[str, Any] | None:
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
