"""Group commit: the frames a session takes together are made durable by one fsync per journal file, each frame
is judged on its own, and a failed fsync undoes exactly the frames it would have made durable.

The fsyncs are the real ones, watched (the descriptor's path recorded before each call); the frames come back
from the journal on disk, read by the recording reader a restart uses."""

from __future__ import annotations

import dataclasses
import errno
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from ingest import DepthFrame, StructuredLightNoise, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import ScanSession
from service.sessions import JournalError, Session, SessionBusy
from service.storage.journal import SessionJournal, read_journal
from tests.utils.server import as_the_server_sees_it

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def frames() -> list[DepthFrame]:
    return [as_the_server_sees_it(f) for f in list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:6]]


@pytest.fixture
def push_session() -> Iterator[Callable[..., Session]]:
    """Push sessions with a journal and no worker (what they take stays queued), their journals closed after."""
    made: list[Session] = []

    def make(folder: Path, *, queue_size: int = 8) -> Session:
        session = Session(
            id="s",
            station="alpha",
            source={"kind": "push"},
            scan=ScanSession(voxel_size=0.01),
            queue_size=queue_size,
            region_options={},
            journal=SessionJournal(folder),
        )
        made.append(session)
        return session

    yield make
    for session in made:
        if session.journal is not None:
            session.journal.close()


@pytest.fixture
def fsyncs(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The names of the files the real os.fsync is called on, in order."""
    names: list[str] = []
    real = os.fsync

    def fsync(fd: int) -> None:
        names.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return names


def same(a: DepthFrame, b: DepthFrame) -> bool:
    return bool(
        a.seq == b.seq
        and np.array_equal(a.depth, b.depth, equal_nan=True)
        and np.array_equal(a.pose, b.pose)
        and np.array_equal(a.K, b.K)
    )


def test_frames_pushed_together_share_one_fsync_per_file(
    tmp_path: Path, frames: list[DepthFrame], fsyncs: list[str], push_session: Callable[..., Session]
) -> None:
    """Five frames one by one: five fsyncs of each file; the same five pushed together: one, and the same
    frames on disk. Strides (README's shedding rule; nothing fuses here, so what is queued stays): one by one,
    each frame after the first finds the ones before it waiting (one: 2x; a quarter of the queue of 8: 4x); in
    a group, an idle worker would take the first at once, so the second is not shed."""
    one_by_one = push_session(tmp_path / "one")
    strides = [one_by_one.push(frame) for frame in frames[:5]]
    assert fsyncs.count("depth.mcap") == 5 and fsyncs.count("frames.jsonl") == 5
    assert strides == [1, 2, 4, 4, 4]
    fsyncs.clear()

    together = push_session(tmp_path / "together")
    outcomes = together.push_frames(frames[:5])
    assert outcomes == [1, 1, 2, 4, 4]
    assert fsyncs.count("depth.mcap") == 1 and fsyncs.count("frames.jsonl") == 1 and fsyncs.count("poses.txt") == 1
    assert together.journal is not None and together.journal.commits == 1
    assert together.frames_received == 5 and together.queue_depth == 5
    back = read_journal(tmp_path / "together")
    assert len(back) == 5 and all(same(a, b) for a, b in zip(frames, back, strict=False))


def test_each_frame_of_a_group_is_taken_or_refused_on_its_own(
    tmp_path: Path, frames: list[DepthFrame], push_session: Callable[..., Session]
) -> None:
    """A frame from another sensor is refused (ValueError), the frames after it are still taken until the queue
    is full (SessionBusy): the journal holds exactly the frames taken, in order."""
    session = push_session(tmp_path / "s", queue_size=3)
    other = dataclasses.replace(frames[1], noise=StructuredLightNoise(axial_base_m=0.002))
    outcomes = session.push_frames([frames[0], other, frames[2], frames[3], frames[4]])
    assert [outcomes[i] for i in (0, 2, 3)] == [1, 1, 4]  # the second fusing at once, then a frame waiting
    assert isinstance(outcomes[1], ValueError) and "this session's sensor" in str(outcomes[1])
    assert isinstance(outcomes[4], SessionBusy)
    assert session.frames_received == 3 and session.queue_depth == 3
    back = read_journal(tmp_path / "s")
    assert [f.seq for f in back] == [frames[i].seq for i in (0, 2, 3)]
    assert all(same(a, b) for a, b in zip([frames[0], frames[2], frames[3]], back, strict=True))


def fail_next_fsync(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    """The next os.fsync of ``name`` fails with EIO (a disk that lost the writes); the ones after it work."""
    real, failed = os.fsync, []

    def fsync(fd: int) -> None:
        if not failed and os.readlink(f"/proc/self/fd/{fd}").endswith(name):
            failed.append(fd)
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def test_a_failed_fsync_undoes_its_whole_group_and_nothing_before_it(
    tmp_path: Path, frames: list[DepthFrame], monkeypatch: pytest.MonkeyPatch, push_session: Callable[..., Session]
) -> None:
    session = push_session(tmp_path / "s")
    assert session.push(frames[0]) == 1
    before = {name: (tmp_path / "s" / name).read_bytes() for name in ("depth.mcap", "frames.jsonl", "poses.txt")}
    fail_next_fsync(monkeypatch, "frames.jsonl")
    outcomes = session.push_frames(frames[1:4])
    assert all(isinstance(o, JournalError) for o in outcomes), outcomes
    assert "the last 3 frames" in str(outcomes[0]) and "Input/output error" in str(outcomes[0])
    assert session.frames_received == 1 and session.queue_depth == 1
    # the files are byte for byte as the acknowledged frame left them
    assert {name: (tmp_path / "s" / name).read_bytes() for name in before} == before
    assert session.push(frames[4]) == 2  # the one frame queued: shed once
    back = read_journal(tmp_path / "s")
    assert [f.seq for f in back] == [frames[0].seq, frames[4].seq]
    assert same(back[0], frames[0]) and same(back[1], frames[4])


def test_a_failed_fsync_of_the_first_group_leaves_a_journal_that_starts_again(
    tmp_path: Path, frames: list[DepthFrame], monkeypatch: pytest.MonkeyPatch, push_session: Callable[..., Session]
) -> None:
    session = push_session(tmp_path / "s")
    fail_next_fsync(monkeypatch, "depth.mcap")
    assert all(isinstance(o, JournalError) for o in session.push_frames(frames[:2]))
    assert read_journal(tmp_path / "s") == []
    assert session.push_frames(frames[2:4]) == [1, 1]
    back = read_journal(tmp_path / "s")
    assert [f.seq for f in back] == [frames[2].seq, frames[3].seq]


def test_concurrent_pushes_are_committed_together_by_whoever_holds_the_push_lock(
    tmp_path: Path, frames: list[DepthFrame], fsyncs: list[str], push_session: Callable[..., Session]
) -> None:
    """Four stations' threads push while a commit is under way (the push lock held here): the next holder
    commits all four with one fsync per file, and each push returns only then, with its own outcome."""
    session = push_session(tmp_path / "s")
    results: dict[int, int | Exception] = {}

    def push(frame: DepthFrame) -> None:
        try:
            results[frame.seq] = session.push(frame)
        except Exception as exc:
            results[frame.seq] = exc

    threads = [threading.Thread(target=push, args=(frame,)) for frame in frames[:4]]
    with session._push_lock:
        for thread in threads:
            thread.start()
        deadline = time.monotonic() + 30
        while len(session._pending) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(session._pending) == 4
        assert results == {}  # none returned before its commit
    for thread in threads:
        thread.join(30)
    assert sorted(results.values()) == [1, 1, 2, 4]  # in the order they came, shed as the queue filled
    assert fsyncs.count("depth.mcap") == 1 and fsyncs.count("frames.jsonl") == 1
    back = read_journal(tmp_path / "s")
    assert sorted(f.seq for f in back) == sorted(f.seq for f in frames[:4])
    by_seq = {f.seq: f for f in frames}
    assert all(same(f, by_seq[f.seq]) for f in back)
