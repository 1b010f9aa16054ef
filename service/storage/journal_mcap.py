"""The journal's MCAP records: one LZ4 chunk per frame, so that each frame is written, read and checked on its own.

depth.mcap is the MCAP magic, a Header, the ImgFrame Schema and its Channel (outside chunks, as the MCAP spec
allows), then per frame a Chunk compressed with LZ4 (as DepthAI's RecordMessage writes them, so DepthAI's
ReplayMessage reads the journal) holding that frame's one Message record, followed by its MessageIndex. A closed
journal ends in DataEnd, a summary (Schema, Channel, Statistics, one ChunkIndex per frame, SummaryOffsets), the
Footer and the magic. Journals written before there were chunks hold bare Message records instead; they are
still read (:func:`message_record`).
"""

from __future__ import annotations

import errno
import os
import struct
import zlib
from functools import cache

import lz4.frame
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.well_known import MessageEncoding, SchemaEncoding

from ingest.frame_codecs import img_frame_schema
from ingest.recording import IMG_FRAME_SCHEMA

MCAP_MAGIC = b"\x89MCAP0\r\n"
SCHEMA_ID = CHANNEL_ID = 1
MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # + start and end time, uncompressed size and CRC, compression's length
_LZ4 = "lz4"


@cache
def _schema() -> Schema:
    data = img_frame_schema().data
    return Schema(id=SCHEMA_ID, name=IMG_FRAME_SCHEMA, encoding=SchemaEncoding.Protobuf, data=data)


def _channel() -> Channel:
    return Channel(
        id=CHANNEL_ID, topic="img_frame", message_encoding=MessageEncoding.Protobuf, schema_id=SCHEMA_ID, metadata={}
    )


def _records(*records: McapRecord) -> bytes:
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    return bytes(builder.end())  # type: ignore[no-untyped-call]


def journal_preamble() -> bytes:
    """What depth.mcap starts with: magic, Header, Schema and Channel."""
    return MCAP_MAGIC + _records(Header(profile="protobuf", library="scanfuse"), _schema(), _channel())


def frame_chunk(data: bytes, *, log_time: int, sequence: int, offset: int) -> tuple[bytes, ChunkIndex]:
    """The bytes of one frame in depth.mcap, written at byte ``offset``: an LZ4 Chunk holding the Message record of
    the ImgFrame protobuf ``data``, then its MessageIndex; and that chunk's ChunkIndex for the summary."""
    message = Message(channel_id=CHANNEL_ID, log_time=log_time, publish_time=log_time, sequence=sequence, data=data)
    raw = _records(message)
    compressed = lz4.frame.compress(raw)
    chunk = _records(
        Chunk(
            compression=_LZ4,
            data=compressed,
            message_start_time=log_time,
            message_end_time=log_time,
            uncompressed_crc=zlib.crc32(raw),
            uncompressed_size=len(raw),
        )
    )
    index = _records(MessageIndex(channel_id=CHANNEL_ID, records=[(log_time, 0)]))
    entry = ChunkIndex(
        message_start_time=log_time,
        message_end_time=log_time,
        chunk_start_offset=offset,
        chunk_length=len(chunk),
        message_index_offsets={CHANNEL_ID: offset + len(chunk)},
        message_index_length=len(index),
        compression=_LZ4,
        compressed_size=len(compressed),
        uncompressed_size=len(raw),
    )
    return chunk + index, entry


def chunk_index_at(fd: int, *, offset: int, length: int) -> ChunkIndex:
    """The ChunkIndex of the frame chunk (+ message index) of ``length`` bytes at ``offset`` of the open file ``fd``,
    read from the chunk's head (a resumed journal's summary indexes the chunks written before the restart).
    OSError (EIO) when no frame chunk starts there."""
    head = os.pread(fd, _CHUNK_HEAD.size + len(_LZ4) + 8, offset)
    if len(head) == _CHUNK_HEAD.size + len(_LZ4) + 8:
        opcode, chunk_body, start, end, size, _crc, name_length = _CHUNK_HEAD.unpack_from(head)
        name = head[_CHUNK_HEAD.size : _CHUNK_HEAD.size + name_length]
        if opcode == Opcode.CHUNK and name == _LZ4.encode() and 9 + chunk_body < length:
            (compressed,) = struct.unpack_from("<Q", head, _CHUNK_HEAD.size + len(_LZ4))
            return ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=offset,
                chunk_length=9 + chunk_body,
                message_index_offsets={CHANNEL_ID: offset + 9 + chunk_body},
                message_index_length=length - 9 - chunk_body,
                compression=_LZ4,
                compressed_size=compressed,
                uncompressed_size=size,
            )
    raise OSError(errno.EIO, f"no frame chunk at byte {offset} of depth.mcap")


def journal_summary(chunks: list[ChunkIndex], *, data_end: int) -> bytes:
    """What closes a journal whose frames' chunks (``chunks``, in file order) end at byte ``data_end``: DataEnd
    (no data CRC: a resumed journal's writer never saw the bytes before the restart), the summary, Footer, magic."""
    start = data_end + len(_records(DataEnd(data_section_crc=0)))
    stamps = [c.message_start_time for c in chunks] or [0]
    statistics = Statistics(
        message_count=len(chunks),
        schema_count=1,
        channel_count=1,
        attachment_count=0,
        metadata_count=0,
        chunk_count=len(chunks),
        message_start_time=min(stamps),
        message_end_time=max(stamps),
        channel_message_counts={CHANNEL_ID: len(chunks)},
    )
    groups: list[tuple[int, list[McapRecord]]] = [
        (Opcode.SCHEMA, [_schema()]),
        (Opcode.CHANNEL, [_channel()]),
        (Opcode.STATISTICS, [statistics]),
        (Opcode.CHUNK_INDEX, list(chunks)),
    ]
    summary, offsets = b"", []
    for opcode, records in groups:
        data = _records(*records)
        offsets.append(SummaryOffset(group_opcode=opcode, group_start=start + len(summary), group_length=len(data)))
        summary += data
    offsets_start = start + len(summary)
    summary += _records(*offsets)
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, start, offsets_start), zlib.crc32(summary))
    footer = Footer(summary_start=start, summary_offset_start=offsets_start, summary_crc=crc)
    return _records(DataEnd(data_section_crc=0)) + summary + _records(footer) + MCAP_MAGIC


def message_record(data: bytes) -> bytes | None:
    """The Message record that the bytes of one frame's range in depth.mcap hold: its LZ4 chunk decompressed (the
    chunk's CRC and its message index checked), or a bare Message record as older journals wrote them; None for
    anything else (damage)."""
    if len(data) < _RECORD_HEAD.size:
        return None
    opcode, body = _RECORD_HEAD.unpack_from(data)
    if opcode == Opcode.MESSAGE:
        return data
    if opcode != Opcode.CHUNK or len(data) < _CHUNK_HEAD.size or 9 + body > len(data):
        return None
    _op, _body, start, _end, size, crc, name_length = _CHUNK_HEAD.unpack_from(data)
    at = _CHUNK_HEAD.size + name_length
    if data[_CHUNK_HEAD.size : at] != _LZ4.encode() or at + 8 > 9 + body:
        return None
    (compressed,) = struct.unpack_from("<Q", data, at)
    if at + 8 + compressed != 9 + body:
        return None
    try:
        raw = lz4.frame.decompress(data[at + 8 : 9 + body])
    except RuntimeError:  # lz4 raises RuntimeError for damaged frames
        return None
    if len(raw) != size or zlib.crc32(raw) != crc or len(raw) < MESSAGE_HEAD.size:
        return None
    if MESSAGE_HEAD.unpack_from(raw)[4] != start:  # the message index names the message's log time
        return None
    expected_index = _records(MessageIndex(channel_id=CHANNEL_ID, records=[(start, 0)]))
    if data[9 + body :] != expected_index:
        return None
    return bytes(raw)
