"""The journal compresses (issue 15, item 4): one LZ4 MCAP chunk per frame, read back bit-exact by our reader, by
mcap's own readers (streamed and indexed) and by DepthAI's ReplayMessage, open or closed, resumed or not."""

from __future__ import annotations

import datetime
import json
import shutil
import time
from pathlib import Path

import depthai as dai
import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.writer import CompressionType, Writer

from ingest import DepthFrame, StructuredLightNoise, open_source
from ingest.frame_codecs import encode_img_frame_raw, img_frame_schema
from ingest.recording import DEPTH_STREAM, IMG_FRAME_SCHEMA, RecordingReader
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.storage.frame_records import FRAMES_FILE, frame_record_line
from service.storage.journal import SessionJournal, read_journal
from service.storage.journal_scan import scan_journal
from tests.utils.server import as_the_server_sees_it

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def shipped() -> list[DepthFrame]:
    """The shipped recording's 640x480 frames as the push route builds them."""
    return [as_the_server_sees_it(f) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING))]


def _zero_frame() -> DepthFrame:
    pose = np.eye(4)
    pose[:3, 3] = [0.5, -0.25, 1.0]
    K = np.array([[2000.0, 0, 2048], [0, 2000.0, 2048], [0, 0, 1]])
    return DepthFrame(
        depth=np.zeros((4096, 4096), np.float32), K=K, pose=pose, timestamp=12.25, seq=7, sensor_id="x",
        noise=StructuredLightNoise(),
    )  # fmt: skip


def _on_disk(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())


def _same(a: DepthFrame, b: DepthFrame) -> bool:
    return (
        np.array_equal(a.depth, b.depth)
        and np.array_equal(a.K, b.K)
        and a.pose is not None
        and b.pose is not None
        and np.array_equal(a.pose, b.pose)
        and (a.seq, a.timestamp) == (b.seq, b.timestamp)
    )


def _replayed(mcap: Path, count: int) -> list[dai.ImgFrame]:
    """The frames DepthAI's own ReplayMessage node reads from ``mcap`` (host-only pipeline)."""
    out: list[dai.ImgFrame] = []
    with dai.Pipeline(False) as pipeline:
        replay = pipeline.create(dai.node.ReplayMessage)
        replay.setReplayFile(str(mcap))
        replay.setFps(200.0)
        replay.setLoop(False)
        queue = replay.out.createOutputQueue(maxSize=16, blocking=True)
        pipeline.start()
        deadline = time.monotonic() + 30
        while len(out) < count and time.monotonic() < deadline:
            message = queue.get(datetime.timedelta(milliseconds=100))
            if message is not None:
                out.append(message)
    return out


def _streamed(mcap: Path) -> list[int]:
    """The sequence numbers mcap's streaming reader (chunk CRCs checked) reads, up to a missing footer."""
    seqs = []
    with mcap.open("rb") as handle:
        try:
            for _, _, message in NonSeekingReader(handle, validate_crcs=True).iter_messages(log_time_order=False):
                seqs.append(message.sequence)
        except EndOfFile:  # an open journal: no footer yet
            pass
    return seqs


def _mcap_readers_agree(mcap: Path, frames: list[DepthFrame]) -> None:
    """mcap's streaming reader and its indexed reader (summary, chunk indexes) give ``frames``."""
    codes = [encode_img_frame_raw(f)[1].tobytes() for f in frames]
    assert _streamed(mcap) == [f.seq for f in frames]
    with mcap.open("rb") as handle:
        reader = SeekingReader(handle, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == summary.statistics.chunk_count == len(frames)
        assert [s.name for s in summary.schemas.values()] == [IMG_FRAME_SCHEMA]
        records = [json.loads(line) for line in (mcap.parent / FRAMES_FILE).read_text().splitlines()]
        indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        assert [(c.chunk_start_offset, c.chunk_length + c.message_index_length) for c in indexes] == [
            (r["mcap_offset"], r["mcap_length"]) for r in records
        ]
        indexed = [(m.sequence, m.data) for _, _, m in reader.iter_messages()]
    assert [seq for seq, _ in indexed] == [f.seq for f in frames]
    assert all(raw in data for raw, (_, data) in zip(codes, indexed, strict=True))


def _replay_matches(mcap: Path, frames: list[DepthFrame]) -> None:
    replayed = _replayed(mcap, len(frames))
    assert [m.getSequenceNum() for m in replayed] == [f.seq for f in frames]
    for message, frame in zip(replayed, frames, strict=True):
        assert np.array_equal(message.getFrame(), encode_img_frame_raw(frame)[1])
        assert np.allclose(message.getTransformation().getIntrinsicMatrix(), frame.K)


@pytest.mark.parametrize("which", ["zero 4096x4096", "shipped 640x480"])
def test_a_journaled_frame_is_compressed_and_reads_back_bit_exact(
    tmp_path: Path, shipped: list[DepthFrame], which: str
) -> None:
    """A 32.6 KB all-zero 4096² PNG was journaled as 33.5 MB (unchunked RAW16); now it takes well under 1% of its
    raw size, and a real frame takes less than its raw size, with every frame back bit-exact, open or closed."""
    frame = _zero_frame() if which.startswith("zero") else shipped[3]
    raw_bytes = frame.depth.size * 2
    journal = SessionJournal(tmp_path / "j")
    journal.append(frame)
    assert journal.size_bytes == _on_disk(tmp_path / "j")
    limit = 0.01 if which.startswith("zero") else 0.6
    assert journal.size_bytes < limit * raw_bytes, (journal.size_bytes, raw_bytes)
    shutil.copytree(tmp_path / "j", tmp_path / "open")  # as a running server (or a crash) leaves it: no footer
    journal.close()
    assert journal.size_bytes == _on_disk(tmp_path / "j")
    for state in ("open", "j"):
        [back] = read_journal(tmp_path / state)
        assert _same(back, frame), state
        [replayed] = RecordingReader(tmp_path / state, use_poses=False)  # what `scanfuse replay` reads
        assert np.array_equal(replayed.depth, frame.depth) and replayed.seq == frame.seq
        _replay_matches(tmp_path / state / DEPTH_STREAM, [frame])
        assert _streamed(tmp_path / state / DEPTH_STREAM) == [frame.seq]
    _mcap_readers_agree(tmp_path / "j" / DEPTH_STREAM, [frame])


def test_a_resumed_journal_closes_with_a_summary_that_indexes_every_chunk(
    tmp_path: Path, shipped: list[DepthFrame]
) -> None:
    """A journal continued after a restart (its writer's state gone) and closed: the summary's chunk indexes, taken
    from the chunks on disk, point at every frame, before the restart and after; all readers agree."""
    frames = shipped[:5]
    folder = tmp_path / "crashed"
    first = SessionJournal(tmp_path / "j")
    for frame in frames[:3]:
        first.append(frame)
    shutil.copytree(tmp_path / "j", folder)  # as a kill leaves it (no summary); a restart continues it in place
    first.close()
    resumed = SessionJournal(folder, existing=scan_journal(folder))
    before = resumed.size_bytes
    assert before == _on_disk(folder)
    for frame in frames[3:]:
        resumed.append(frame)
    assert resumed.size_bytes == _on_disk(folder) > before
    resumed.close()
    assert resumed.size_bytes == _on_disk(folder)
    assert all(_same(a, b) for a, b in zip(read_journal(folder), frames, strict=True))
    _mcap_readers_agree(folder / DEPTH_STREAM, frames)
    _replay_matches(folder / DEPTH_STREAM, frames)


def _write_unchunked(folder: Path, frames: list[DepthFrame]) -> None:
    """``folder``'s journal as scanfuse wrote it before it compressed: bare Message records, ranges naming them."""
    with (folder / DEPTH_STREAM).open("wb") as handle, (folder / FRAMES_FILE).open("wb") as records:
        writer = Writer(handle, use_chunking=False, compression=CompressionType.NONE)
        writer.start(profile="protobuf", library="scanfuse")
        schema = writer.register_schema(name=IMG_FRAME_SCHEMA, encoding="protobuf", data=img_frame_schema().data)
        channel = writer.register_channel(topic="img_frame", message_encoding="protobuf", schema_id=schema)
        for frame in frames:
            data, raw = encode_img_frame_raw(frame)
            stamp = round(frame.timestamp * 1e9)
            writer.add_message(channel, log_time=stamp, data=data, publish_time=stamp, sequence=frame.seq)
            end = handle.tell()
            length = 31 + len(data)
            records.write(frame_record_line(frame, raw, mcap_offset=end - length, mcap_length=length))


def test_journals_written_before_compression_are_read_and_compressed_when_continued(
    tmp_path: Path, shipped: list[DepthFrame]
) -> None:
    """Journals on users' disks hold bare (unchunked) Message records: they still read back whole, and a restart
    that continues one rewrites it chunked (the old files kept in quarantine/), then takes frames again."""
    frames = shipped[:4]
    folder = tmp_path / "j"
    journal = SessionJournal(folder)
    journal.append(frames[0])  # calibration, manifest and poses as the journal writes them
    journal.close()
    _write_unchunked(folder, frames[:3])
    old_size = (folder / DEPTH_STREAM).stat().st_size
    assert (folder / DEPTH_STREAM).read_bytes()[json.loads((folder / FRAMES_FILE).read_text().splitlines()[0])[
        "mcap_offset"]] == 0x05  # fmt: skip
    assert all(_same(a, b) for a, b in zip(read_journal(folder), frames[:3], strict=True))
    scan = scan_journal(folder)
    assert scan.unchunked and scan.damaged == 0 and len(scan.records) == 3
    continued = SessionJournal(folder, existing=scan)
    assert continued.size_bytes == _on_disk(folder)  # before the rewrite: the files found
    continued.append(frames[3])
    continued.close()
    assert continued.size_bytes == _on_disk(folder)  # after it (quarantine/ not counted)
    assert continued.quarantine is not None and (continued.quarantine / DEPTH_STREAM).stat().st_size == old_size
    data = (folder / DEPTH_STREAM).read_bytes()
    offsets = [json.loads(line)["mcap_offset"] for line in (folder / FRAMES_FILE).read_text().splitlines()]
    assert [data[offset] for offset in offsets] == [0x06] * 4  # every frame a chunk now
    assert len(data) < old_size
    assert all(_same(a, b) for a, b in zip(read_journal(folder), frames, strict=True))
    _mcap_readers_agree(folder / DEPTH_STREAM, frames)
