"""Durable sessions: kill -9 mid-stream, restart, and every acknowledged frame is back in the fused state."""

from __future__ import annotations

import json
import logging
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.sync.client import connect

from ingest import DepthFrame, StructuredLightNoise, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import ScanSession
from service.sessions import SessionClosed, SessionLimits
from tests.utils.server import (
    ALPHA,
    BETA,
    as_the_server_sees_it,
    call,
    frame_query,
    free_port,
    png16,
    png_header,
    start_server,
    stream_message,
)

pytestmark = pytest.mark.timeout(300)
FULL_STRIDE = SessionLimits(max_shed_stride=1)  # compared with frames fused at full resolution: no shedding


def test_kill_9_then_restart_restores_every_acknowledged_frame(tmp_path: Path) -> None:
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:6]
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    with (tmp_path / "first.log").open("w") as log:
        server = start_server(tmp_path / "data", port, log)
        try:
            status, created = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
            assert status == 201
            session = created["id"]
            for frame in frames:
                url = f"{base}/sessions/{session}/frames?{frame_query(frame)}"
                status, _ = call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")
                assert status == 202
        finally:
            server.send_signal(signal.SIGKILL)  # right after the last acknowledgement: fusion may lag behind
            server.wait(timeout=20)

    reference = ScanSession(voxel_size=0.01, points_options={"min_depth_m": 0.1, "max_depth_m": 8.0})
    for frame in frames:
        reference.add_frame(as_the_server_sees_it(frame))
    expected = reference.snapshot()

    with (tmp_path / "second.log").open("w") as log:
        server = start_server(tmp_path / "data", port, log)
        try:
            deadline = time.monotonic() + 120
            while True:
                status, info = call("GET", f"{base}/sessions/{session}", token=ALPHA)
                assert status == 200, info  # the session is back, for its owner
                if info["frames_integrated"] == len(frames) or time.monotonic() > deadline:
                    break
                time.sleep(0.3)
            assert info["frames_integrated"] == 6 and info["frames_rejected"] == 0 and info["state"] == "running"
            assert info["points"] == reference.summary.points and info["cells"] == len(expected)
            cloud = call("GET", f"{base}/sessions/{session}/cloud?max_points=5000000", token=ALPHA)[1]
            assert cloud["step"] == 1
            assert np.allclose(np.array(cloud["positions"]), expected.positions, atol=1e-5)
            assert np.array_equal(np.array(cloud["count"]), expected.count)
            assert call("GET", f"{base}/sessions/{session}", token=BETA)[0] == 404  # still alpha's
            # and it takes new frames where it left off
            frame = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[6]
            url = f"{base}/sessions/{session}/frames?{frame_query(frame)}"
            assert call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")[0] == 202
        finally:
            server.terminate()
            server.wait(timeout=30)


def test_a_torn_last_write_is_dropped_and_the_rest_restored(tmp_path: Path) -> None:
    from service.storage.journal import SessionJournal, read_journal

    frames = [as_the_server_sees_it(f) for f in list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:3]]
    journal = SessionJournal(tmp_path / "s")
    for frame in frames:
        journal.append(frame)
    # a crash in the middle of the third frame's write
    mcap = tmp_path / "s" / "depth.mcap"
    mcap.write_bytes(mcap.read_bytes()[:-5000])
    back = read_journal(tmp_path / "s")
    assert [f.seq for f in back] == [0, 1]
    for a, b in zip(frames, back, strict=False):
        assert np.array_equal(a.depth, b.depth) and np.array_equal(a.pose, b.pose) and np.array_equal(a.K, b.K)
    with pytest.raises(ValueError, match="this session's sensor"):
        journal.append(DepthFrame(**{**frames[0].__dict__, "noise": StructuredLightNoise(axial_base_m=0.002)}))
    journal.close()


def test_stopped_source_sessions_come_back_with_the_same_cloud(tmp_path: Path) -> None:
    """A finished synthetic scan and a looping recording stopped by the station keep their clouds through a clean
    restart and a kill -9: the restart fuses the same frames of the source again, and the session stays stopped."""
    data, port = tmp_path / "data", free_port()
    base = f"http://127.0.0.1:{port}"

    def cloud(session: str) -> tuple[dict[str, Any], Any]:
        deadline = time.monotonic() + 120
        while (status := call("GET", f"{base}/sessions/{session}", token=ALPHA)[1])["state"] != "stopped":
            assert time.monotonic() < deadline, status
            time.sleep(0.1)
        positions = call("GET", f"{base}/sessions/{session}/cloud?max_points=5000000", token=ALPHA)[1]["positions"]
        return status, np.asarray(positions)

    with (tmp_path / "serve.log").open("w") as log:
        process = start_server(data, port, log)
        try:
            body = {"source": {"kind": "synthetic", "scene": "sphere", "frames": 6}}
            sphere = call("POST", f"{base}/sessions", token=ALPHA, body=body)[1]["id"]
            recording = {"kind": "recording", "path": str(sample_path(DEFAULT_RECORDING)), "loop": True}
            looping = call("POST", f"{base}/sessions", token=ALPHA, body={"source": recording})[1]["id"]
            deadline = time.monotonic() + 120
            while call("GET", f"{base}/sessions/{looping}", token=ALPHA)[1]["frames_integrated"] < 3:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            assert call("POST", f"{base}/sessions/{looping}/stop", token=ALPHA)[0] == 200
            before = {session: cloud(session) for session in (sphere, looping)}
            for restart in ("clean", "kill -9"):
                if restart == "clean":
                    process.terminate()
                else:
                    process.send_signal(signal.SIGKILL)
                process.wait(timeout=30)
                process = start_server(data, port, log)
                for session, (status, positions) in before.items():
                    again, positions_again = cloud(session)
                    for key in ("frames_integrated", "frames_rejected", "points", "cells"):
                        assert again[key] == status[key], (restart, session, key)
                    np.testing.assert_allclose(positions_again, positions, atol=1e-5)
            assert before[looping][0]["frames_integrated"] >= 3 and before[sphere][0]["frames_integrated"] == 6
        finally:
            process.kill()
            process.wait(timeout=30)


def test_a_stopped_session_folder_is_a_complete_recording(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Issue 15, item 14: a stop finishes the journal's MCAP (summary and footer) while the server runs, so that
    ``scanfuse replay`` of the folder (open_source) reads every frame with no error; an open journal (no footer
    yet) reads to its last whole frame with no error and no warning."""
    from ingest.recording import RecordingReader
    from service.sessions import SessionManager
    from service.storage.journal import SessionJournal

    frames = [as_the_server_sees_it(f) for f in list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:3]]
    open_journal = SessionJournal(tmp_path / "open")
    for frame in frames:
        open_journal.append(frame)
    with caplog.at_level(logging.WARNING):
        back = list(RecordingReader(tmp_path / "open", use_poses=False))
    assert [f.seq for f in back] == [f.seq for f in frames] and caplog.records == []
    assert all(np.array_equal(a.depth, b.depth) for a, b in zip(frames, back, strict=True))
    open_journal.close()

    manager = SessionManager(queue_size=4, region_options={}, points_options={}, data_dir=tmp_path / "data")
    session = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    for frame in frames:
        session.push(frame)
    manager.stop(session.id, station="s")
    folder = tmp_path / "data" / "sessions" / session.id
    reader = RecordingReader(folder)
    assert reader.frame_count == 3  # from the MCAP's summary: the footer is there
    assert [f.seq for f in reader] == [f.seq for f in frames]
    with caplog.at_level(logging.WARNING):  # what ``scanfuse replay`` reads
        replayed = list(open_source("recording", path=folder))
    assert [f.seq for f in replayed] == [f.seq for f in frames] and caplog.records == []
    session.wait(30)
    with pytest.raises(SessionClosed):
        session.push(frames[0])


def _pushed_session(data: Path, frames: list[DepthFrame]) -> str:
    """A push session holding ``frames``, left as kill -9 leaves it (no clean shutdown, the journal open)."""
    from service.sessions import SessionManager

    manager = SessionManager(queue_size=8, region_options={}, points_options={}, data_dir=data, limits=FULL_STRIDE)
    session = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    for frame in frames:
        session.push(frame)
    deadline = time.monotonic() + 120
    while session.status()["frames_integrated"] < len(frames) and time.monotonic() < deadline:
        time.sleep(0.05)
    return session.id


def _restored(data: Path, frames: int) -> Any:
    from service.sessions import SessionManager

    [session] = SessionManager(
        queue_size=8, region_options={}, points_options={}, data_dir=data, limits=FULL_STRIDE
    ).restore()
    deadline = time.monotonic() + 120
    while session.status()["frames_integrated"] < frames and time.monotonic() < deadline:
        time.sleep(0.05)
    return session


def test_damage_in_the_middle_of_a_journal_skips_only_the_damaged_frames(tmp_path: Path) -> None:
    """Issue 15, item 8: a flipped byte in frame 1's pixels and one in frame 3's frames.jsonl record used to end the
    journal at frame 0, and the restart's rewrite deleted frames 2-5 from disk. Now the intact frames after the
    damage come back (the same cloud as fusing them directly), the status reports the damage, and the files as they
    were are kept byte for byte in quarantine/ beside the repaired journal."""
    from service.storage.journal import read_journal

    frames = [as_the_server_sees_it(f) for f in list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:7]]
    session_id = _pushed_session(tmp_path / "data", frames[:6])
    folder = tmp_path / "data" / "sessions" / session_id
    mcap = bytearray((folder / "depth.mcap").read_bytes())
    record = json.loads((folder / "frames.jsonl").read_bytes().split(b"\n")[1])
    mcap[record["mcap_offset"] + record["mcap_length"] // 2] ^= 0x10  # inside frame 1's LZ4-compressed pixels
    (folder / "depth.mcap").write_bytes(bytes(mcap))
    lines = (folder / "frames.jsonl").read_bytes().split(b"\n")
    lines[3] = lines[3].replace(b'"seq": 3', b'"seq": 8')
    (folder / "frames.jsonl").write_bytes(b"\n".join(lines))
    damaged = {name: (folder / name).read_bytes() for name in ("depth.mcap", "frames.jsonl")}

    session = _restored(tmp_path / "data", 4)
    status = session.status()
    assert status["journal_damage"]["damaged_frames"] == 2 and status["frames_integrated"] == 4
    reference = ScanSession(voxel_size=0.01, points_options={})
    for index in (0, 2, 4, 5):
        reference.add_frame(frames[index])
    assert status["points"] == reference.summary.points and status["cells"] == len(reference.snapshot())
    quarantine = Path(status["journal_damage"]["quarantine"])
    assert quarantine.parent == folder / "quarantine"
    assert {name: (quarantine / name).read_bytes() for name in damaged} == damaged  # nothing acknowledged deleted
    back = read_journal(folder)
    assert [f.seq for f in back] == [0, 2, 4, 5]
    assert all(np.array_equal(b.depth, frames[b.seq].depth) for b in back)
    session.push(frames[6])  # and the repaired journal takes frames again
    assert [f.seq for f in read_journal(folder)] == [0, 2, 4, 5, 6]
    session.stop()


def test_an_intact_journal_is_continued_in_place_and_streamed(tmp_path: Path) -> None:
    """Issue 15, item 11: a restart rewrote every journal (fsync per frame) and kept every frame in memory for the
    session's life; now an intact journal is appended to where it ends (the same files, nothing rewritten, no
    quarantine) and its frames are fused from disk, one at a time."""
    from service.storage.journal import read_journal

    frames = [as_the_server_sees_it(f) for f in list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:4]]
    session_id = _pushed_session(tmp_path / "data", frames[:3])
    folder = tmp_path / "data" / "sessions" / session_id
    inodes = {name: (folder / name).stat().st_ino for name in ("depth.mcap", "frames.jsonl")}
    before = (folder / "depth.mcap").read_bytes()
    session = _restored(tmp_path / "data", 3)
    assert session.status()["frames_integrated"] == 3 and session.status()["journal_damage"] is None
    session.push(frames[3])
    assert {name: (folder / name).stat().st_ino for name in inodes} == inodes
    assert (folder / "depth.mcap").read_bytes()[: len(before)] == before  # appended, not rewritten
    assert not (folder / "quarantine").exists() and not (folder / ".rewrite").exists()
    assert [f.seq for f in read_journal(folder)] == [0, 1, 2, 3]
    session.stop()


def test_a_restored_session_counts_its_journaled_frames_as_received_before_it_fuses_them(tmp_path: Path) -> None:
    """A station that lost an acknowledgement in a restart asks ``frames_received`` whether its frame arrived
    (``scanfuse stream``). It had counted the restored frames one by one as the replay fused them, so a station
    asking during the replay sent a journaled frame again and it was fused twice (the stream CLI's restart test
    failed once in ~8 runs: 46 frames received of 45)."""
    from service.sessions import SessionManager
    from service.storage.journal import read_journal

    frames = [as_the_server_sees_it(f) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING))]
    session_id = _pushed_session(tmp_path / "data", frames[:8])
    manager = SessionManager(queue_size=8, region_options={}, points_options={}, data_dir=tmp_path / "data",
                             limits=FULL_STRIDE)  # fmt: skip
    [session] = manager.restore()
    during = session.status()
    assert during["frames_integrated"] < 8  # still replaying (8 frames take ~0.3 s to fuse): else this shows nothing
    assert during["frames_received"] == 8  # the journal's frames, whether fused yet or not
    session.push(frames[8])
    assert session.status()["frames_received"] == 9
    deadline = time.monotonic() + 120
    while session.status()["frames_integrated"] < 9 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert (session.status()["frames_received"], session.status()["frames_integrated"]) == (9, 9)
    assert [f.seq for f in read_journal(tmp_path / "data" / "sessions" / session_id)] == list(range(9))
    session.stop()


def test_a_journal_damaged_after_its_scan_counts_only_the_frames_that_came_back(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The restore counts the scanned journal's frames as received before it replays them (above); a frame
    damaged on disk between the scan and its replay is skipped, and the count is corrected to the frames fused."""
    from service.sessions import SessionManager
    from service.storage.journal_scan import scan_journal

    frames = [as_the_server_sees_it(f) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING))]
    session_id = _pushed_session(tmp_path / "data", frames[:4])
    folder = tmp_path / "data" / "sessions" / session_id
    scan = scan_journal(folder)
    assert len(scan.records) == 4
    last = scan.records[-1]
    with open(folder / "depth.mcap", "r+b") as mcap:  # the last frame's chunk, damaged after the scan
        mcap.seek(last["mcap_offset"] + last["mcap_length"] // 2)
        mcap.write(b"\xff" * 64)
    manager = SessionManager(queue_size=8, region_options={}, points_options={}, data_dir=tmp_path / "data",
                             limits=FULL_STRIDE)  # fmt: skip
    session = manager.create(  # what restore() does with its scan, given this one taken before the damage
        station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True, session_id=session_id, restored=scan,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    settled = (3, 3)  # the count is corrected once the replay has ended: waited for, not slept for
    while (session.status()["frames_received"], session.status()["frames_integrated"]) != settled:
        if time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert (session.status()["frames_received"], session.status()["frames_integrated"]) == settled
    assert f"session {session_id}: 3 of its 4 journaled frames restored" in caplog.text
    session.stop()


_STRACE = ["strace", "-f", "-qq", "-yy", "-s", "48", "-e", "signal=none", "-e"]
_TRACED = "write,pwrite64,writev,fsync,fdatasync,rename,renameat,renameat2,mkdir,mkdirat,sendto,sendmsg"


def _syscalls(trace: Path) -> list[tuple[str, str]]:
    """(syscall, its arguments with file descriptors as paths) in the order they finished, from ``strace -f -yy``
    output (a call another thread interrupted is split into "<unfinished ...>" and "<... resumed>" lines)."""
    events: list[tuple[str, str]] = []
    pending: dict[str, tuple[str, str]] = {}
    for line in trace.read_text(errors="replace").splitlines():
        pid, _, rest = line.partition(" ")
        rest = rest.lstrip()
        if rest.startswith("<..."):
            name, args = pending.pop(pid, ("?", ""))
            events.append((name, args + rest))
            continue
        name, _, args = rest.partition("(")
        if rest.endswith("<unfinished ...>"):
            pending[pid] = (name, args)
            if name in ("sendto", "sendmsg", "write", "writev"):  # a response counts from when it is sent
                events.append((name, args))
                pending[pid] = ("resumed", args)
        else:
            events.append((name, args))
    return events


def _index(events: list[tuple[str, str]], name: str, *parts: str, after: int = -1) -> int:
    for index, (event, args) in enumerate(events):
        if index > after and event.startswith(name) and all(part in args for part in parts):
            return index
    raise AssertionError(f"no {name} with {parts} after event {after}")


@contextmanager
def _traced_server(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A real server with strace attached (its base URL, the trace file); the trace is whole once this ends."""
    data, port, trace = tmp_path / "data", free_port(), tmp_path / "strace.txt"
    base = f"http://127.0.0.1:{port}"
    with (tmp_path / "serve.log").open("w") as log:
        server = start_server(data, port, log)
        tracer = subprocess.Popen(
            [*_STRACE, f"trace={_TRACED}", "-o", str(trace), "-p", str(server.pid)],
            stderr=log,
        )
        try:
            deadline = time.monotonic() + 60
            while "HTTP/1.1 200" not in (trace.read_text(errors="replace") if trace.exists() else ""):
                assert time.monotonic() < deadline and tracer.poll() is None, "strace could not attach"
                call("GET", f"{base}/health")
                time.sleep(0.2)
            yield base, trace
        finally:
            tracer.send_signal(signal.SIGINT)  # detaches
            tracer.wait(timeout=30)
            server.terminate()
            server.wait(timeout=30)


@pytest.mark.skipif(shutil.which("strace") is None, reason="needs strace")
def test_nothing_is_acknowledged_before_it_is_durable(tmp_path: Path) -> None:
    """The durability protocol itself, from the server's real system calls (strace): kill -9 cannot show that
    fsync happens (the page cache survives SIGKILL), a power loss would. Creating a session: session.json written,
    fsync'ed, renamed into place, its folder fsync'ed (and the new folder's entry in sessions/) before the 201; a
    push: the frame's bytes written to depth.mcap and frames.jsonl and both fsync'ed before the 202."""
    frame = next(iter(open_source("recording", path=sample_path(DEFAULT_RECORDING))))
    with _traced_server(tmp_path) as (base, trace):
        status, created = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
        assert status == 201
        url = f"{base}/sessions/{created['id']}/frames?{frame_query(frame)}"
        assert call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")[0] == 202
    events = _syscalls(trace)
    folder = str((tmp_path / "data" / "sessions" / created["id"]).resolve())
    created_at = _index(events, "send", "HTTP/1.1 201")
    entry = _index(events, "mkdir", folder)
    assert entry < _index(events, "fsync", f"{folder.rsplit('/', 1)[0]}>", after=entry) < created_at
    written = _index(events, "write", f"{folder}/.session.json.partial>")
    synced = _index(events, "fsync", f"{folder}/.session.json.partial>", after=written)
    renamed = _index(events, "rename", ".session.json.partial", after=synced)
    assert _index(events, "fsync", f"{folder}>", after=renamed) < created_at
    accepted_at = _index(events, "send", "HTTP/1.1 202", after=created_at)
    for name in ("depth.mcap", "frames.jsonl"):
        written = _index(events, "write", f"{folder}/{name}>", after=created_at)
        assert _index(events, "fsync", f"{folder}/{name}>", after=written) < accepted_at, name


@pytest.mark.skipif(shutil.which("strace") is None, reason="needs strace")
def test_frames_sent_together_over_the_stream_share_fsyncs_and_each_ack_follows_its_own(tmp_path: Path) -> None:
    """Group commit, from the server's real system calls: eight frames sent over ``WS /sessions/{id}/ingest``
    before any acknowledgement is read. Each frame's bytes are written to depth.mcap and frames.jsonl and an fsync
    of each file follows before its ack is sent; the frames that waited together share those fsyncs."""
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:8]
    with _traced_server(tmp_path) as (base, trace):
        status, created = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
        assert status == 201
        url = f"{base.replace('http', 'ws')}/sessions/{created['id']}/ingest"
        with connect(url, additional_headers={"Authorization": f"Bearer {ALPHA}"}, proxy=None) as ws:
            for frame in frames:
                ws.send(stream_message(png_header(frame), png16(frame.depth)))
            acks = [json.loads(ws.recv(timeout=60)) for _ in frames]
    assert [(a["type"], a["seq"]) for a in acks] == [("ack", f.seq) for f in frames]
    events = _syscalls(trace)
    folder = str((tmp_path / "data" / "sessions" / created["id"]).resolve())
    sent = [_index(events, "send", f'\\"seq\\": {f.seq},') for f in frames]  # the server's ack of each frame
    assert sent == sorted(sent)
    for name in ("depth.mcap", "frames.jsonl"):
        writes = [
            i for i, (event, args) in enumerate(events) if event.startswith("write") and f"{folder}/{name}>" in args
        ]
        syncs = [i for i, (event, args) in enumerate(events) if event == "fsync" and f"{folder}/{name}>" in args]
        assert len(writes) == len(frames), name  # one write per frame, in the order sent
        for write, ack in zip(writes, sent, strict=True):
            assert any(write < sync < ack for sync in syncs), (name, write, ack)
        assert len(syncs) < len(frames), (name, len(syncs))


def test_a_journal_with_no_intact_frame_goes_to_quarantine_whole(tmp_path: Path) -> None:
    """A journal whose only frame is damaged: the restart used to open its files anew over it (deleting the
    acknowledged, damaged bytes); now they are moved into quarantine/ as they were and a new journal starts."""
    from service.storage.journal import read_journal

    frames = [as_the_server_sees_it(f) for f in list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:2]]
    session_id = _pushed_session(tmp_path / "data", frames[:1])
    folder = tmp_path / "data" / "sessions" / session_id
    mcap = bytearray((folder / "depth.mcap").read_bytes())
    mcap[len(mcap) // 2] ^= 0x01
    (folder / "depth.mcap").write_bytes(bytes(mcap))
    session = _restored(tmp_path / "data", 0)
    damage = session.status()["journal_damage"]
    assert damage["damaged_frames"] == 1 and session.status()["frames_integrated"] == 0
    assert (Path(damage["quarantine"]) / "depth.mcap").read_bytes() == bytes(mcap)
    session.push(frames[1])
    assert [f.seq for f in read_journal(folder)] == [frames[1].seq]
    assert (Path(damage["quarantine"]) / "depth.mcap").read_bytes() == bytes(mcap)
    session.stop()
