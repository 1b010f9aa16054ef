"""`scanfuse replay SESSION_FOLDER` of a session journal (issue 15, item 14): an open journal whose last write was
torn ends at its last whole frame with a warning; damage inside the file still raises."""

from __future__ import annotations

import json
import logging
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from ingest import DepthFrame, RecordingError
from ingest.recording import DEPTH_STREAM, RecordingReader
from service.storage.journal import SessionJournal
from tests.utils.recordings import frame_from_raw, raw_frames

pytestmark = pytest.mark.timeout(60)


def _journal(folder: Path, frames: list[DepthFrame], *, closed: bool) -> list[dict[str, int]]:
    """A session journal of ``frames`` (its MCAP open, as a running or killed server leaves it, or closed);
    the byte range of each frame's chunk."""
    journal = SessionJournal(folder)
    for frame in frames:
        journal.append(frame)
    if closed:
        journal.close()
    else:
        shutil.copytree(folder, folder.with_name(folder.name + "-open"))
        journal.close()
        shutil.rmtree(folder)
        folder.with_name(folder.name + "-open").rename(folder)
    return [json.loads(line) for line in (folder / "frames.jsonl").read_text().splitlines()]


def test_a_journal_torn_in_its_last_frame_replays_its_whole_frames(
    tmp_path: Path, rng: np.random.Generator, caplog: pytest.LogCaptureFixture
) -> None:
    """`scanfuse replay SESSION_FOLDER` of a journal whose server died writing frame 3: frames 0-2, no error."""
    frames = [frame_from_raw(raw, seq=i, timestamp=i / 30) for i, raw in enumerate(raw_frames(4, rng))]
    records = _journal(tmp_path / "j", frames, closed=False)
    mcap = tmp_path / "j" / DEPTH_STREAM
    last = records[-1]
    mcap.write_bytes(mcap.read_bytes()[: last["mcap_offset"] + last["mcap_length"] // 3])
    with caplog.at_level(logging.WARNING, logger="scanfuse.recording"):
        back = list(RecordingReader(tmp_path / "j", use_poses=False))
    assert [f.seq for f in back] == [0, 1, 2]
    assert all(np.array_equal(a.depth, b.depth) for a, b in zip(back, frames, strict=False))
    assert f"{last['mcap_length'] // 3} bytes after its last whole record left out, 3 frames read" in caplog.text


@pytest.mark.parametrize("closed", [False, True])
def test_damage_inside_a_journal_still_raises(tmp_path: Path, rng: np.random.Generator, closed: bool) -> None:
    """Not a torn end: a damaged chunk with more records after it raises, open or closed; so does a closed file
    (a footer) whose record claims more bytes than the file holds."""
    frames = [frame_from_raw(raw, seq=i, timestamp=i / 30) for i, raw in enumerate(raw_frames(4, rng))]
    records = _journal(tmp_path / "j", frames, closed=closed)
    mcap = tmp_path / "j" / DEPTH_STREAM
    original = mcap.read_bytes()
    data = bytearray(original)
    data[records[1]["mcap_offset"] + records[1]["mcap_length"] // 2] ^= 0x40  # frame 1's compressed pixels
    mcap.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=r"corrupt or truncated MCAP after 1 frames"):
        list(RecordingReader(tmp_path / "j", use_poses=False))
    if closed:
        data = bytearray(original)
        struct.pack_into(
            "<Q", data, records[2]["mcap_offset"] + 1, len(data)
        )  # frame 2 read, then it runs past the end
        mcap.write_bytes(bytes(data))
        with pytest.raises(RecordingError, match=r"after 3 frames: a record runs past the end of the file"):
            list(RecordingReader(tmp_path / "j", use_poses=False))
