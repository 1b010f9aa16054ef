"""Faults (issue 8): kill -9 during ingestion, a full disk, damaged recordings and journals, an OAK that goes away.

Each check measures what happened and adds a row to the reliability report (``report`` in conftest.py). Server
checks run a real `scanfuse serve` (tests/service/test_durability.py's launcher) over loopback.
"""

from __future__ import annotations

import dataclasses
import http.client
import io
import json
import resource
import shutil
import signal
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import depthai as dai
import numpy as np
import pytest
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

import service.sessions.session
from ingest import DepthFrame, DeviceNotFoundError, IngestError, StereoNoise, register_source
from ingest.depthai_io import depth_frame_from_imgframe, frames_from_queues, make_imgframe
from ingest.images import metres_to_depth_units
from ingest.recording import DEPTH_STREAM, RecordingReader
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import ScanSession
from service.sessions import SessionManager
from service.storage.frame_records import FRAMES_FILE
from service.storage.journal import SessionJournal, read_journal
from tests.utils.reliability import Report, sized
from tests.utils.server import (
    ALPHA,
    as_the_server_sees_it,
    call,
    frame_query,
    free_port,
    launch_server,
    png16,
    start_server,
    wait_until_up,
)

POINTS = {"min_depth_m": 0.1, "max_depth_m": 8.0}  # the server's defaults
SAMPLE = sample_path(DEFAULT_RECORDING)


@pytest.fixture(scope="module")
def recorded() -> list[DepthFrame]:
    """The shipped recording's 45 frames (640x480, with poses)."""
    return list(RecordingReader(SAMPLE))


def shrunk(frame: DepthFrame, step: int) -> DepthFrame:
    """Every ``step``-th pixel of a real frame, intrinsics scaled to match (smaller frames: more trials)."""
    K = np.diag([1.0 / step, 1.0 / step, 1.0]) @ frame.K
    return dataclasses.replace(frame, depth=np.ascontiguousarray(frame.depth[::step, ::step]), K=K)


def numbered(frames: list[DepthFrame], count: int) -> list[DepthFrame]:
    """``count`` frames cycling through ``frames``, with their own sequence numbers and timestamps."""
    return [dataclasses.replace(frames[i % len(frames)], seq=i, timestamp=round(i / 30.0, 6)) for i in range(count)]


def journal_growth(frames: list[DepthFrame], folder: Path) -> list[tuple[int, int]]:
    """(depth.mcap bytes, all journal files' bytes) after each of ``frames``, journaled as the server journals
    them (measured: the journal compresses, so what a frame takes depends on its content)."""
    journal = SessionJournal(folder)
    sizes = []
    for frame in frames:
        journal.append(as_the_server_sees_it(frame))
        sizes.append(((folder / DEPTH_STREAM).stat().st_size, journal.size_bytes))
    journal.close()
    return sizes


def push(base: str, session: str, frame: DepthFrame) -> tuple[int, Any]:
    """POST one frame as a PNG, waiting out 429s."""
    url = f"{base}/sessions/{session}/frames?{frame_query(frame)}"
    while True:
        status, answer = call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")
        if status != 429:
            return status, answer
        time.sleep(0.02)


def fused(base: str, session: str, frames: int, timeout_s: float = 120.0) -> dict[str, Any]:
    """The session's status once it has fused ``frames`` frames (or the timeout passed)."""
    deadline = time.monotonic() + timeout_s
    while True:
        status, info = call("GET", f"{base}/sessions/{session}", token=ALPHA)
        assert status == 200, info
        if info["frames_integrated"] + info["frames_rejected"] >= frames or time.monotonic() > deadline:
            return dict(info)
        time.sleep(0.1)


@dataclasses.dataclass
class Expected:
    """An uninterrupted in-process run over a session's frames (as the server decodes them)."""

    frames: int
    points: int
    cells: int
    positions: np.ndarray
    count: np.ndarray

    @classmethod
    def of(cls, frames: list[DepthFrame]) -> Expected:
        reference = ScanSession(voxel_size=0.01, points_options=POINTS)
        for frame in frames:
            reference.add_frame(as_the_server_sees_it(frame))
        snapshot = reference.snapshot()
        return cls(len(frames), reference.summary.points, len(snapshot), snapshot.positions, snapshot.count)

    def check(self, base: str, session: str, *, cloud: bool = True) -> None:
        info = fused(base, session, self.frames)
        assert (info["frames_integrated"], info["frames_rejected"]) == (self.frames, 0), info
        assert (info["points"], info["cells"]) == (self.points, self.cells), info
        if cloud:
            answer = call("GET", f"{base}/sessions/{session}/cloud?max_points=5000000", token=ALPHA)[1]
            assert answer["step"] == 1
            assert np.allclose(np.array(answer["positions"]).reshape(-1, 3), self.positions, atol=1e-5)
            assert np.array_equal(np.array(answer["count"]), self.count)


# ---------------------------------------------------------------------------------------------- kill -9


class Pusher(threading.Thread):
    """Pushes frames one after another until the server goes away; counts what was acknowledged."""

    def __init__(self, base: str, session: str, frames: list[DepthFrame]) -> None:
        super().__init__(daemon=True)
        self.base, self.session, self.frames = base, session, frames
        self.acked = 0
        self.attempted = 0  # frames sent (the last one may be on disk without its 202)

    def run(self) -> None:
        for frame in self.frames:
            self.attempted += 1
            try:
                status, answer = push(self.base, self.session, frame)
            except (OSError, http.client.HTTPException):  # the server died mid-request or mid-answer
                return
            assert status == 202, answer
            self.acked += 1


@pytest.mark.timeout(sized(1500, 240))
def test_kill_9_at_random_moments_restores_every_acknowledged_frame(
    tmp_path: Path, recorded: list[DepthFrame], report: Report
) -> None:
    """Each trial: a new push session, frames pushed back to back, SIGKILL after a random delay; then a restart
    must bring back every session with every acknowledged frame (and at most the one in flight), each fused
    exactly like an uninterrupted in-process run over the same frames. Every fourth trial instead kills the
    restart itself at a random moment (while it reads and rewrites the journals), before any push. Sessions
    checked over a few restarts are deleted, so that restarts stay short."""
    trials = sized(28, 3)
    rng = np.random.default_rng(8)
    frames = numbered([shrunk(f, 4) for f in recorded], 400)  # 160x120 real frames, more than a trial can push
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    data = tmp_path / "data"
    expected: dict[str, Expected] = {}
    unchecked: list[Pusher] = []
    acked = restored_extra = ingest_kills = restart_kills = deleted = 0
    startup_s = 5.0

    def verify() -> None:
        nonlocal restored_extra, deleted
        for pusher in unchecked:
            n = len(read_journal(data / "sessions" / pusher.session))  # what the restart restored (and rewrote)
            assert pusher.acked <= n <= pusher.attempted, (pusher.acked, n, pusher.attempted)
            restored_extra += n - pusher.acked
            expected[pusher.session] = Expected.of(pusher.frames[:n])
            expected[pusher.session].check(base, pusher.session)
        for session, state in expected.items():
            state.check(base, session, cloud=False)
        unchecked.clear()
        while len(expected) > 3:  # keep restarts short: sessions verified over several restarts are deleted
            session = next(iter(expected))
            assert call("DELETE", f"{base}/sessions/{session}", token=ALPHA)[0] == 204
            del expected[session]
            deleted += 1

    for trial in range(trials):
        with (tmp_path / f"serve-{trial}.log").open("w") as log:
            started = time.monotonic()
            server = launch_server(data, port, log)
            try:
                if trial % 4 == 3:  # kill the restart while it restores
                    time.sleep(rng.uniform(0.5, startup_s))
                    restart_kills += 1
                    continue
                wait_until_up(server, port)
                startup_s = time.monotonic() - started
                verify()
                status, created = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
                assert status == 201, created
                pusher = Pusher(base, created["id"], frames)
                pusher.start()
                time.sleep(rng.uniform(0.0, 1.5))
                ingest_kills += 1
            finally:
                server.send_signal(signal.SIGKILL)
                server.wait(timeout=20)
        if trial % 4 != 3:
            pusher.join(timeout=30)
            acked += pusher.acked
            unchecked.append(pusher)
    with (tmp_path / "serve-last.log").open("w") as log:
        server = start_server(data, port, log)
        try:
            verify()
        finally:
            server.terminate()
            server.wait(timeout=30)
    report.add(
        "faults",
        "kill -9 of the server at random moments (ingestion; every 4th during the restart)",
        amount=f"{trials} kills ({ingest_kills} during ingestion, {restart_kills} during a restart), "
        f"{acked} acknowledged frames in {ingest_kills} sessions",
        result=f"all {acked} acknowledged frames restored, fused state equal to an uninterrupted run in "
        f"{ingest_kills}/{ingest_kills} sessions (each rechecked after later restarts); {restored_extra} frames "
        "on disk but unacknowledged at the kill also restored",
    )


def test_kill_9_while_a_restart_rewrites_the_journal_loses_nothing(
    tmp_path: Path, recorded: list[DepthFrame], report: Report
) -> None:
    """Regression: a restart rewrote each journal in place (delete, then write again), so a kill -9 during that
    rewrite lost acknowledged frames. The kill here lands the moment a rewrite has begun, or once the restart is
    done: an intact journal is now continued in place, so a restart no longer rewrites it at all."""
    trials = sized(5, 1)
    frames = numbered([shrunk(f, 2) for f in recorded], 90)
    port = free_port()
    data = tmp_path / "data"
    with (tmp_path / "first.log").open("w") as log:
        server = start_server(data, port, log)
        try:
            base = f"http://127.0.0.1:{port}"
            session = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})[1]["id"]
            for frame in frames:
                assert push(base, session, frame)[0] == 202
        finally:
            server.terminate()
            server.wait(timeout=30)
    folder = data / "sessions" / session
    mid_rewrite = 0
    for trial in range(trials):
        inode = (folder / DEPTH_STREAM).stat().st_ino
        with (tmp_path / f"killed-{trial}.log").open("w") as log:
            server = launch_server(data, port, log)
            try:
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline and server.poll() is None:
                    rewriting = (folder / ".rewrite" / DEPTH_STREAM).exists()
                    try:
                        replaced = (folder / DEPTH_STREAM).stat().st_ino != inode
                    except FileNotFoundError:
                        replaced = True
                    if rewriting or replaced or _answers(port):
                        break
            finally:
                server.send_signal(signal.SIGKILL)
                server.wait(timeout=20)
            mid_rewrite += rewriting and not replaced
        assert len(read_journal(folder)) == len(frames)
    with (tmp_path / "last.log").open("w") as log:
        server = start_server(data, port, log)
        try:
            Expected.of(frames).check(f"http://127.0.0.1:{port}", session)
        finally:
            server.terminate()
            server.wait(timeout=30)
    report.add(
        "faults",
        "kill -9 while a restart rewrites a session's journal",
        amount=f"{trials} kill(s), a journal of {len(frames)} frames",
        result=f"{mid_rewrite}/{trials} kills landed mid-rewrite (an intact journal is continued in place, not "
        f"rewritten); all {len(frames)} frames restored and fused as an uninterrupted run",
    )


def _answers(port: int) -> bool:
    """Whether a server on ``port`` answers /health yet (restored and serving)."""
    try:
        return call("GET", f"http://127.0.0.1:{port}/health")[0] == 200
    except OSError:
        time.sleep(0.01)
        return False


# -------------------------------------------------------------------------------------------- disk full


def _mount_tmpfs(path: Path, size: str) -> str:
    """Mount a tmpfs of ``size`` at ``path``; the reason it cannot be done, or "" once mounted."""
    if shutil.which("mount") is None:
        return "no mount command"
    path.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True, check=False
    )
    return "" if result.returncode == 0 else result.stderr.strip() or f"mount exited {result.returncode}"


def _free_bytes(path: Path) -> int:
    stat = shutil.disk_usage(path)
    return int(stat.free)


def test_a_full_data_disk_refuses_frames_with_507_and_resumes_when_space_returns(
    tmp_path: Path, recorded: list[DepthFrame], report: Report
) -> None:
    """A real full disk: the data directory lives on a 16 MiB tmpfs, filled with a ballast file until three
    frames fit. A tmpfs needs mount (root with CAP_SYS_ADMIN: true here and on a root CI runner, not in an
    unprivileged container, where this test skips with mount's own message; the RLIMIT_FSIZE test below runs
    everywhere). The kernel answers ENOSPC mid-write, exactly as a full disk does.

    Checked: the push is refused with 507 naming the data directory and the bytes; nothing of the refused frame
    is counted or left in the journal, which still loads with exactly the acknowledged frames; a clean shutdown
    on the full disk and a restart on it (the intact journal continued in place, not rewritten) keep every frame; once
    the ballast is gone the session takes the refused frames, and its fused state equals an uninterrupted run.
    """
    disk = tmp_path / "disk"
    problem = _mount_tmpfs(disk, "16m")
    if problem:
        pytest.skip(f"cannot mount a size-limited tmpfs here ({problem}); the RLIMIT_FSIZE test covers the rest")
    try:
        _disk_full_scenario(tmp_path, disk, recorded, report)
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def _disk_full_scenario(tmp_path: Path, disk: Path, recorded: list[DepthFrame], report: Report) -> None:
    frames = numbered(recorded, 8)
    growth = journal_growth(frames[:4], tmp_path / "measured")  # about 180 kB a frame, compressed
    room = growth[2][1] + (growth[3][1] - growth[2][1]) // 2  # three frames and a half (files round to 4 kB pages)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    data = disk / "data"
    logs = tmp_path / "logs"
    logs.mkdir()
    with (logs / "a.log").open("w") as log:
        server = start_server(data, port, log)
        try:
            session = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})[1]["id"]
            folder = data / "sessions" / session
            ballast = disk / "ballast"
            ballast.write_bytes(b"\0" * (_free_bytes(disk) - room))
            acked, refusals = 0, []
            for frame in frames:
                status, answer = push(base, session, frame)
                if status != 202:
                    refusals.append((status, answer))
                    break
                acked += 1
            assert acked == 3 and refusals[0][0] == 507, (acked, refusals)
            detail = refusals[0][1]["detail"]
            assert "insufficient storage" in detail and str(folder) in detail and "No space left on device" in detail
            assert f"frame #{acked}" in detail and "bytes free there" in detail
            assert push(base, session, frames[acked])[0] == 507  # still full: refused again, the same way
            info = fused(base, session, acked)
            assert (info["frames_received"], info["frames_integrated"], info["state"]) == (acked, acked, "running")
            journal = read_journal(folder)  # the live files, as a crash would leave them
            assert [f.seq for f in journal] == list(range(acked))
            assert all(
                np.array_equal(a.depth, as_the_server_sees_it(b).depth) for a, b in zip(journal, frames, strict=False)
            )
        finally:
            server.terminate()  # a clean shutdown with the disk still full
            server.wait(timeout=30)
    assert [f.seq for f in read_journal(folder)] == list(range(acked))
    with (logs / "b.log").open("w") as log:
        server = start_server(data, port, log)  # restart on the full disk: the intact journal is continued in place
        try:
            Expected.of(frames[:acked]).check(base, session)
            status, answer = push(base, session, frames[acked])
            assert status == 507 and f"frame #{acked} " in answer["detail"], answer
            ballast.unlink()  # space returns
            for frame in frames[acked:]:
                assert push(base, session, frame)[0] == 202
            Expected.of(frames).check(base, session)
        finally:
            server.terminate()
            server.wait(timeout=30)
    with (logs / "c.log").open("w") as log:
        server = start_server(data, port, log)
        try:
            Expected.of(frames).check(base, session)
        finally:
            server.terminate()
            server.wait(timeout=30)
    report.add(
        "faults",
        "disk full while appending (16 MiB tmpfs, ENOSPC)",
        amount=f"{len(frames)} frames of 640x480, {acked} fit, 3 pushes refused (one after a restart on the full disk)",
        result="507 naming the data dir and the bytes; journal intact with the acknowledged frames through a clean "
        f"shutdown and a restart on the full disk; after space returned all {len(frames)} frames taken, fused state "
        "equal to an uninterrupted run",
    )


def test_a_file_size_limit_refuses_frames_with_507_and_resumes_when_lifted(
    tmp_path: Path, recorded: list[DepthFrame], report: Report
) -> None:
    """The portable disk-full check (no mount needed): the server runs under RLIMIT_FSIZE, so the kernel refuses
    the journal write that would pass three and a half frames (EFBIG). Regression: the kernel's SIGXFSZ for that
    write killed the server (DepthAI installs a handler for it that aborts), so the journal now refuses such a
    write itself. The limit
    is set on, and later lifted from, the running server with prlimit (same user, no privilege): the lifting
    is the space returning. Per file, not per disk, and EFBIG rather than ENOSPC: the tmpfs test is the real one."""
    frames = numbered(recorded, 6)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    growth = journal_growth(frames[:4], tmp_path / "measured")
    limit = growth[2][0] + (growth[3][0] - growth[2][0]) // 2  # three frames fit in the journal's MCAP, the fourth not
    unlimited = resource.getrlimit(resource.RLIMIT_FSIZE)
    with (tmp_path / "serve.log").open("w") as log:
        server = start_server(tmp_path / "data", port, log)
        try:
            resource.prlimit(server.pid, resource.RLIMIT_FSIZE, (limit, unlimited[1]))
            session = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})[1]["id"]
            statuses = [push(base, session, frame)[0] for frame in frames[:4]]
            assert statuses == [202, 202, 202, 507], statuses
            status, answer = push(base, session, frames[3])
            assert status == 507 and "File too large" in answer["detail"] and "file-size limit" in answer["detail"]
            assert server.poll() is None  # not killed by SIGXFSZ
            resource.prlimit(server.pid, resource.RLIMIT_FSIZE, unlimited)
            for frame in frames[3:]:
                assert push(base, session, frame)[0] == 202
            Expected.of(frames).check(base, session)
            journal = read_journal(tmp_path / "data" / "sessions" / session)
            assert [f.seq for f in journal] == list(range(len(frames)))
        finally:
            server.terminate()
            server.wait(timeout=30)
    report.add(
        "faults",
        f"file-size limit hit while appending (RLIMIT_FSIZE {limit / 1e6:.2f} MB, EFBIG)",
        amount=f"{len(frames)} frames of 640x480, 2 pushes refused",
        result="507 with the reason; server alive; after the limit was lifted all frames taken, journal and fused "
        "state equal to an uninterrupted run",
    )


# ------------------------------------------------------------------------------- damaged recordings


def _record_ends(data: bytes) -> list[tuple[int, int]]:
    """(end offset, frames in it) of each top-level MCAP record that holds messages (a Message or a Chunk)."""
    ends = []
    offset = 8  # the magic
    records = iter(StreamReader(io.BytesIO(data), emit_chunks=True).records)
    while offset + 9 <= len(data):
        opcode, length = data[offset], struct.unpack_from("<Q", data, offset + 1)[0]
        record = next(records)
        offset += 9 + length
        if opcode == 0x05:
            assert isinstance(record, Message)
            ends.append((offset, 1))
        elif opcode == 0x06:
            assert isinstance(record, Chunk)
            ends.append((offset, sum(isinstance(r, Message) for r in breakup_chunk(record))))
        elif opcode == 0x0F:  # DataEnd: the summary follows
            break
    return ends


def _damaged(data: bytes, rng: np.random.Generator) -> tuple[bytes, int, str]:
    """``data`` truncated at, or with 1-16 random bytes written at, a random offset; (bytes, offset, what)."""
    offset = int(rng.integers(0, len(data)))
    if rng.random() < 0.5:
        return data[:offset], offset, "truncated"
    size = int(rng.integers(1, 17))
    noise = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
    damaged = data[:offset] + noise + data[offset + size :]
    return damaged[: len(data)], offset, "corrupted"


def _intact_frames(ends: list[tuple[int, int]], offset: int) -> int:
    return sum(n for end, n in ends if end <= offset)


def _same(a: DepthFrame, b: DepthFrame) -> bool:
    return (
        np.array_equal(a.depth, b.depth)
        and np.array_equal(a.K, b.K)
        and (a.pose is None) == (b.pose is None)
        and (a.pose is None or b.pose is None or np.array_equal(a.pose, b.pose))
        and (a.seq, a.timestamp, a.sensor_id) == (b.seq, b.timestamp, b.sensor_id)
    )


@pytest.mark.timeout(sized(600, 120))
def test_the_shipped_recording_damaged_at_random_offsets_loads_up_to_the_damage(
    tmp_path: Path, recorded: list[DepthFrame], report: Report
) -> None:
    """depth.mcap of ingest/samples/redkitchen (LZ4 chunks, as DepthAI's RecordMessage writes them) truncated
    or overwritten with random bytes at a random offset: the reader yields the original frames (identical) up
    to the damage, at least every frame in a chunk wholly before it, then stops with a RecordingError naming
    the file (the caller's warning); never another exception, never a wrong frame, never longer than 10 s."""
    trials = sized(150, 20)
    rng = np.random.default_rng(81)
    data = (SAMPLE / DEPTH_STREAM).read_bytes()
    ends = _record_ends(data)
    assert sum(n for _, n in ends) == len(recorded)
    folder = tmp_path / "rec"
    shutil.copytree(SAMPLE, folder)
    slowest, stopped = 0.0, 0
    for _ in range(trials):
        damaged, offset, what = _damaged(data, rng)
        (folder / DEPTH_STREAM).write_bytes(damaged)
        started = time.monotonic()
        frames: list[DepthFrame] = []
        try:
            for frame in RecordingReader(folder):
                frames.append(frame)
        except IngestError as exc:
            assert str(folder) in str(exc), exc
            stopped += 1
        slowest = max(slowest, time.monotonic() - started)
        assert slowest < 10.0
        assert len(frames) >= _intact_frames(ends, offset), (what, offset, len(frames))
        assert all(_same(a, b) for a, b in zip(frames, recorded, strict=False)), (what, offset)  # a prefix, unaltered
    report.add(
        "faults",
        "shipped recording (redkitchen depth.mcap) truncated or corrupted at random offsets",
        amount=f"{trials} trials (half truncated, half 1-16 random bytes)",
        result=f"every frame before the damage loaded unaltered, no wrong frame; {stopped} stopped with a "
        f"RecordingError naming the file, none crashed; slowest {slowest:.2f} s",
        lost="only frames at or after the damage",
    )


@pytest.mark.timeout(sized(600, 120))
def test_session_journals_damaged_at_random_offsets_restore_up_to_the_damage(
    tmp_path: Path, recorded: list[DepthFrame], report: Report
) -> None:
    """A session journal (12 frames; as a crash leaves it, or cleanly closed) with its depth.mcap or frames.jsonl
    truncated or overwritten with random bytes at a random offset: read_journal (what a restart uses) never
    raises and returns original frames only, unaltered and in order: at least every frame whose MCAP message and
    record both end before the damage, and the intact frames after it (each record names its own message)."""
    trials = sized(150, 20)
    rng = np.random.default_rng(82)
    frames = [as_the_server_sees_it(f) for f in numbered([shrunk(f, 4) for f in recorded], 12)]
    bases = {}
    for state in ("open", "closed"):
        journal = SessionJournal(tmp_path / state)
        for frame in frames:
            journal.append(frame)
        if state == "closed":
            journal.close()
        bases[state] = {name: (tmp_path / state / name).read_bytes() for name in (DEPTH_STREAM, FRAMES_FILE)}
        journal.close()  # "open": its bytes were taken before the summary, as a crash leaves them
    mcap_ends = {state: _record_ends(files[DEPTH_STREAM]) for state, files in bases.items()}
    folder = tmp_path / "damaged"
    shutil.copytree(tmp_path / "open", folder)
    slowest, kept_all, fewer = 0.0, 0, 0
    for trial in range(trials):
        state = ("open", "closed")[trial % 2]
        name = DEPTH_STREAM if rng.random() < 0.6 else FRAMES_FILE
        for part, original in bases[state].items():
            (folder / part).write_bytes(original)
        damaged, offset, what = _damaged(bases[state][name], rng)
        (folder / name).write_bytes(damaged)
        if name == DEPTH_STREAM:
            intact = _intact_frames(mcap_ends[state], offset)
        else:
            intact = bases[state][FRAMES_FILE][:offset].count(b"\n")
        started = time.monotonic()
        back = read_journal(folder)
        slowest = max(slowest, time.monotonic() - started)
        assert slowest < 10.0
        assert intact <= len(back) <= len(frames), (state, name, what, offset, len(back))
        seqs = [a.seq for a in back]
        assert seqs == sorted(set(seqs)), (state, name, what, offset, seqs)  # in order, none twice
        for a in back:  # frames after the damage come back too (issue 15, item 8), each its own, unaltered
            b = frames[a.seq]
            assert _same(a, dataclasses.replace(b, sensor_id=a.sensor_id)), (state, name, what, offset, a.seq)
        kept_all += len(back) == len(frames)
        fewer += len(back) < len(frames)
    report.add(
        "faults",
        "session journals (depth.mcap or frames.jsonl) truncated or corrupted at random offsets",
        amount=f"{trials} trials over open and closed journals of 12 frames",
        result=f"never raised; every intact frame restored unaltered, no wrong frame; {fewer} skipped damaged "
        f"frames with a warning, {kept_all} lost nothing (damage in unused bytes); slowest {slowest:.2f} s",
        lost="only the damaged frames (and a torn last write)",
    )


def test_a_journal_frame_damaged_in_its_pixels_is_not_restored(tmp_path: Path, recorded: list[DepthFrame]) -> None:
    """Regression: the journal's MCAP has no checksums, so a flipped byte in a frame's pixels used to be restored
    as a wrong frame (and a lost message shifted every later frame onto another frame's pose)."""
    frames = [as_the_server_sees_it(f) for f in numbered([shrunk(f, 4) for f in recorded], 4)]
    journal = SessionJournal(tmp_path / "j")
    for frame in frames:
        journal.append(frame)
    journal.close()
    mcap = tmp_path / "j" / DEPTH_STREAM
    data = bytearray(mcap.read_bytes())
    ends = _record_ends(bytes(data))
    middle = (ends[1][0] + ends[2][0]) // 2  # inside frame 2's pixels
    data[middle] ^= 0xFF
    mcap.write_bytes(bytes(data))
    back = read_journal(tmp_path / "j")
    assert [f.seq for f in back] == [0, 1, 3]  # frame 2 skipped, frame 3 after it still read (issue 15, item 8)
    assert all(np.array_equal(b.depth, frames[b.seq].depth) for b in back)
    record = json.loads((tmp_path / "j" / FRAMES_FILE).read_text().splitlines()[0])
    assert {"seq", "timestamp", "pose", "depth_crc32", "crc32", "mcap_offset", "mcap_length"} <= set(record)


# --------------------------------------------------------------------------------- OAK disconnects

NOISE = StereoNoise(baseline_m=0.075, sigma_disparity_px=0.1)


class HostSideOak:
    """An OAK whose device side is this test: frames enter real DepthAI host-side MessageQueues, which
    ``ingest.depthai_io.frames_from_queues`` (the OAK source's own reader) drains. Unplugging is done at that
    boundary, as a device loss shows there: the queue closed (XLink gone), the pipeline stopped, or silence."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.present = True
        self.queue: dai.MessageQueue | None = None
        self.running = False
        self.connections = 0

    def frames(self) -> Iterator[DepthFrame]:
        if not self.present:
            raise DeviceNotFoundError("no OAK device found; connect one (USB3 or PoE) and check `scanfuse devices`")
        self.queue, self.running = dai.MessageQueue("depth", 64, False), True
        self.connections += 1
        yield from frames_from_queues(
            self.queue, is_running=lambda: self.running, noise=NOISE, sensor_id="oak-host", frame_timeout_s=2.0
        )

    def send(self, frame: DepthFrame) -> DepthFrame:
        """Queue ``frame`` as StereoDepth would; returns it as it leaves DepthAI (float32 intrinsics and all)."""
        assert self.queue is not None
        raw = metres_to_depth_units(frame.depth, metres_per_unit=0.001)
        socket = dai.CameraBoardSocket.CAM_C
        message = make_imgframe(raw, K=frame.K, timestamp=frame.timestamp, seq=frame.seq, socket=socket)
        self.queue.send(message)
        return depth_frame_from_imgframe(message, noise=NOISE, sensor_id="oak-host")

    def unplug(self, how: str) -> None:
        self.present = False
        if how == "queue closed":
            assert self.queue is not None
            self.queue.close()
        elif how == "pipeline stopped":
            self.running = False
        # "silent": frames just stop coming


OAK = HostSideOak()


@register_source("oak-host-queues")
def _open_host_side_oak(**_: object) -> Iterator[DepthFrame]:
    return OAK.frames()


def _until(condition: Any, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


@pytest.mark.timeout(sized(600, 120))
def test_an_oak_that_disconnects_mid_stream_is_reported_keeps_its_data_and_resumes(
    monkeypatch: pytest.MonkeyPatch, recorded: list[DepthFrame], report: Report
) -> None:
    """A camera session fed through DepthAI's host-side queues; each trial sends a few real frames, then the
    device goes away at the queue boundary (a random one of: queue closed, pipeline stopped, silence), stays
    away for a random while, and comes back. Checked: the status says "reconnecting" with the cause, the fused
    data stays as it was, frames fuse again once the device is back, the disconnects are counted, and every frame
    delivered is processed exactly once. Then a stop while reconnecting must stop it."""
    monkeypatch.setattr(service.sessions.session, "RECONNECT_DELAY_S", 0.05)
    trials = sized(20, 3)
    OAK.reset()
    manager = SessionManager(queue_size=8, region_options={}, points_options=POINTS)
    session = manager.create(station="s", source={"kind": "oak-host-queues"}, voxel_size=0.01, fidelity=False)
    try:
        sent, seen, final = _disconnect_trials(session, recorded, trials)
    finally:
        session.stop()
        if OAK.queue is not None:
            OAK.queue.close()  # no worker left waiting on a DepthAI queue at exit
        session.wait(10.0)
    report.add(
        "faults",
        "OAK disconnecting mid-stream (at DepthAI's host-side queue)",
        amount=f"{trials} disconnects ({', '.join(f'{n} {k}' for k, n in sorted(seen.items()))}), {len(sent)} frames",
        result=f'status "reconnecting" with the cause each time, fused data unchanged while away, resumed on '
        f"return; all {len(sent)} delivered frames processed once ({final['frames_integrated']} fused, "
        f"{final['frames_rejected']} rejected by registration); stop while reconnecting stops",
    )


def _disconnect_trials(
    session: Any, recorded: list[DepthFrame], trials: int
) -> tuple[list[DepthFrame], dict[str, int], dict[str, Any]]:
    """The trials of the OAK test: (frames sent, disconnects by kind, final status)."""
    rng = np.random.default_rng(84)
    source = [dataclasses.replace(shrunk(f, 4), pose=None, noise=NOISE) for f in recorded]
    frames = numbered(source, 200)
    sent: list[DepthFrame] = []
    causes = {"queue closed": "pipeline stopped", "pipeline stopped": "pipeline stopped", "silent": "no depth frame"}
    seen: dict[str, int] = {}

    def settled() -> bool:
        status = session.status()
        return bool(status["frames_integrated"] + status["frames_rejected"] == len(sent))

    for trial in range(trials):
        _until(lambda n=trial + 1: OAK.connections == n and OAK.queue is not None)  # type: ignore[misc]
        for _ in range(int(rng.integers(1, 4))):
            sent.append(OAK.send(frames[len(sent)]))
        _until(settled)
        before = session.status()
        assert before["state"] == "running"
        how = str(rng.choice(list(causes)))
        seen[how] = seen.get(how, 0) + 1
        OAK.unplug(how)
        _until(lambda: session.status()["state"] == "reconnecting")
        status = session.status()
        assert causes[how] in status["error"] and status["disconnects"] == trial + 1, status
        time.sleep(float(rng.uniform(0.1, 0.4)))  # away: every reopen finds no device
        status = session.status()
        assert status["state"] == "reconnecting" and "no OAK device found" in status["error"], status
        for key in ("frames_integrated", "frames_rejected", "points", "cells"):
            assert status[key] == before[key], (key, status, before)  # the data is kept
        OAK.present = True
    _until(lambda: OAK.connections == trials + 1 and OAK.queue is not None)
    sent.append(OAK.send(frames[len(sent)]))
    _until(settled)
    final = session.status()
    assert final["state"] == "running" and final["frames_received"] == len(sent)
    # No comparison with an uninterrupted run: frames without a pose are registered by Open3D's ICP, whose
    # OpenMP reductions differ from run to run (two in-process runs over the same frames differ in cells, and
    # under load even in which frames registration rejects), so only "every frame delivered was fused or
    # rejected, none lost or doubled" is exact here. The kill -9 check compares fused states (frames with poses).
    # a stop while reconnecting stops it (it used to be ignored: the session kept reconnecting for ever)
    OAK.unplug("queue closed")
    _until(lambda: session.status()["state"] == "reconnecting")
    session.stop()
    session.wait(5.0)
    assert session.status()["state"] == "stopped"
    return sent, seen, final
