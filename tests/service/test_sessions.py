"""SessionManager without HTTP: a live source that goes away is reopened; a full queue says so."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import service.sessions.session
from ingest import DepthFrame, DeviceDisconnectedError, open_source, register_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from ingest.sources.synthetic import open_synthetic
from service.sessions import SessionBusy, SessionClosed, SessionLimits, SessionManager, StationBusy

OPENED: list[int] = []


@register_source("camera-that-drops-out")
def _flaky_camera(**_: object) -> Iterator[DepthFrame]:
    """Stands in for an OAK (the one thing that cannot run here): the first connection drops after 2 frames."""
    OPENED.append(1)
    frames = list(open_synthetic(scene="plane", frames=2, width=160, height=100, focal_px=100.0))
    yield from frames
    if len(OPENED) == 1:
        raise DeviceDisconnectedError("oak-test: the device pipeline stopped; no more frames")


def manager() -> SessionManager:
    return SessionManager(queue_size=2, region_options={}, points_options={}, data_dir=None)


def test_a_camera_that_drops_out_is_reconnected(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(service.sessions.session, "RECONNECT_DELAY_S", 0.05)
    OPENED.clear()
    session = manager().create(station="s", source={"kind": "camera-that-drops-out"}, voxel_size=0.01, fidelity=True)
    session.wait(30)
    assert len(OPENED) == 2
    status = session.status()
    assert status["state"] == "stopped" and status["frames_integrated"] == 4
    assert "device pipeline stopped" in status["error"]


def test_a_full_queue_refuses_instead_of_growing() -> None:
    session = manager().create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    frames = list(open_synthetic(scene="sphere", frames=1, width=160, height=100, focal_px=100.0))
    accepted, refused = 0, 0
    for _ in range(40):
        try:
            session.push(frames[0])
            accepted += 1
        except SessionBusy:
            refused += 1
    assert refused > 0 and accepted >= 2
    deadline = time.monotonic() + 30
    while session.status()["frames_integrated"] < accepted and time.monotonic() < deadline:
        time.sleep(0.05)
    assert session.status()["frames_integrated"] == accepted  # every accepted frame was fused
    assert np.isfinite(session.status()["mean_confidence"])
    session.stop()


def test_a_stopped_push_session_stays_stopped_through_crashes(tmp_path: Path) -> None:
    """Regression (issue 15, item 9): a restore saved "running" over "stopped" (the stop after it was never saved),
    so a second crash brought the session back running and taking frames. Each manager below is dropped without
    its clean shutdown, as kill -9 leaves the data dir."""
    frames = list(open_synthetic(scene="sphere", frames=2, width=160, height=100, focal_px=100.0))
    first = persistent(tmp_path)
    session = first.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    for frame in frames:
        session.push(frame)
    first.stop(session.id, station="s")
    session.wait(30)
    for crash in range(3):
        [back] = persistent(tmp_path).restore()
        back.wait(30)
        saved = json.loads((tmp_path / "sessions" / session.id / "session.json").read_text())
        assert (back.status()["state"], saved["state"], crash) == ("stopped", "stopped", crash)
        assert back.status()["frames_integrated"] == 2
        with pytest.raises(SessionClosed):
            back.push(frames[0])


def persistent(data_dir: Path) -> SessionManager:
    return SessionManager(queue_size=4, region_options={}, points_options={}, data_dir=data_dir)


def test_a_stations_frames_waiting_for_fusion_are_bounded_in_bytes_over_all_its_sessions() -> None:
    """Regression (issue 15, item 3): eight queued 4096^2 frames held 512 MB per session, and a station could open
    sixteen sessions. Now the bytes of decoded frames waiting for fusion are the station's, over its sessions."""
    frame = next(iter(open_synthetic(scene="sphere", frames=1, width=160, height=100, focal_px=100.0)))
    share = int(2.5 * frame.depth.nbytes)
    limited = SessionManager(
        queue_size=8,
        region_options={},
        points_options={},
        limits=SessionLimits(station_queued_frame_bytes=share),
    )
    mine = [limited.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True) for _ in range(2)]
    other = limited.create(station="t", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    accepted, refused = [0, 0], 0
    for i in range(40):
        try:
            mine[i % 2].push(frame)
            accepted[i % 2] += 1
        except StationBusy as exc:
            assert "SCANFUSE_SERVER__STATION_QUEUED_FRAME_BYTES" in str(exc)
            refused += 1
        assert limited.load.queued("s") <= share
    other.push(frame)  # the other station's share is its own
    other.push(frame)
    assert refused > 0 and min(accepted) >= 1, (accepted, refused)
    deadline = time.monotonic() + 30
    while [s.status()["frames_integrated"] for s in mine] != accepted and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [s.status()["frames_integrated"] for s in mine] == accepted  # every accepted frame was fused
    assert limited.load.queued("s") == 0  # and its bytes given back
    limited.delete(other.id, station="t")
    assert limited.load.queued("t") == 0  # a deleted session's queued frames give their share back too


def test_pushes_racing_a_delete_are_journaled_whole_or_refused(tmp_path: Path) -> None:
    """Regression (issue 15, item 12): delete closed the journal outside the push lock. Pushes from four threads
    race a delete: each is accepted (journaled and counted) or refused with
    SessionClosed; none fails half-way."""
    frames = list(open_synthetic(scene="sphere", frames=1, width=160, height=100, focal_px=100.0))
    data = tmp_path / "data"
    sessions = persistent(data)
    session = sessions.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    outcomes: list[str] = []

    def pusher() -> None:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # until the delete refuses it (refusals while busy are quick)
            try:
                session.push(frames[0])
                outcomes.append("accepted")
            except (SessionBusy, StationBusy):
                outcomes.append("busy")
            except SessionClosed:
                outcomes.append("closed")
                return
            except Exception as exc:  # what must not happen
                outcomes.append(f"{type(exc).__name__}: {exc}")
                return

    threads = [threading.Thread(target=pusher) for _ in range(4)]
    for thread in threads:
        thread.start()
    time.sleep(0.05)
    sessions.delete(session.id, station="s")
    for thread in threads:
        thread.join(30)
    assert set(outcomes) <= {"accepted", "busy", "closed"}, sorted(set(outcomes))
    assert "closed" in outcomes and outcomes.count("accepted") == session.frames_received


def _niceness(native_id: int) -> int:
    """A thread's niceness as Linux reports it (/proc/self/task/<tid>/stat, field 19)."""
    stat = Path(f"/proc/self/task/{native_id}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[16])


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="per-thread niceness is read from Linux's /proc")
def test_a_push_session_streams_until_its_frames_stop_and_refreshes_at_a_lower_priority(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Between two frames nothing is queued, yet the station is still streaming: the live refresh defers while
    frames came within PUSH_QUIET_S; its kernel runs at LIVE_REFRESH_NICENESS, while fusion's thread, and the
    refresh's own (which holds the cloud's lock to take and put back the statistics), stay where they were."""
    from service.pipeline import LIVE_REFRESH_NICENESS
    from tests.utils.server import as_the_server_sees_it

    monkeypatch.setattr(service.sessions.session, "PUSH_QUIET_S", 3.0)
    frames = [as_the_server_sees_it(f) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING))][:12]
    session = SessionManager(queue_size=16, region_options={}, points_options={}, data_dir=None).create(
        station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True
    )
    seen: dict[str, int] = {}  # thread name -> niceness, sampled while the threads run

    def sample() -> None:
        for thread in threading.enumerate():
            if thread.name in ("stats", "stats-kernel", f"session-{session.id}") and thread.native_id is not None:
                try:
                    seen[thread.name] = _niceness(thread.native_id)
                except FileNotFoundError:  # it ended meanwhile
                    pass

    start = time.monotonic()
    for frame in frames:
        session.push(frame)
    while session.scan.summary.frames < len(frames) or not {"stats", "stats-kernel"} <= seen.keys():
        sample()
        if time.monotonic() - start > 60:
            pytest.fail(f"not fused with a live refresh seen in time: {seen}")
    assert session.queue_depth == 0 and time.monotonic() - start < 3.0  # the test's premise: within the window
    assert session.streaming()  # nothing queued, but the last frame came less than PUSH_QUIET_S ago
    normal = _niceness(threading.get_native_id())
    assert seen["stats-kernel"] == max(LIVE_REFRESH_NICENESS, normal)
    assert seen["stats"] == seen[f"session-{session.id}"] == normal
    monkeypatch.setattr(service.sessions.session, "PUSH_QUIET_S", 0.0)
    assert not session.streaming()
    status = session.status()  # a REST read with nothing queued is exact
    assert status["stale_frames"] == 0 and session.scan.cloud.deferred_cells == 0
    session.stop()
    session.wait(30)
    assert session.state == "stopped" and not session.streaming()


def test_a_listing_reads_the_statistics_as_they_are_and_a_sessions_own_read_brings_them_up_to_date() -> None:
    """``status(refresh=False)`` (each session of ``GET /sessions``, which the live page polls) never refreshes: with
    every refresh held back it says how many frames its statistics lag, and its mean confidence is the last
    refresh's; ``status()`` (``GET /sessions/{id}``), with nothing queued, is exact: the same as a reference cloud
    that fused the same frames and was refreshed."""
    from service.pipeline import ScanSession
    from tests.utils.server import as_the_server_sees_it

    frames = [as_the_server_sees_it(f) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING))][:3]
    manager = SessionManager(  # compared with frames fused at full resolution: no shedding
        queue_size=8, region_options={}, points_options={}, data_dir=None, limits=SessionLimits(max_shed_stride=1)
    )
    session = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    session.push(frames[0])
    deadline = time.monotonic() + 60
    while session.status()["stale_frames"] != 0 or session.scan.summary.frames < 1:  # fused and refreshed
        assert time.monotonic() < deadline
        time.sleep(0.01)
    first = session.status(refresh=False)["mean_confidence"]
    with session.scan.cloud._refresh_lock:  # no refresh can finish: a read that refreshed would wait here
        for frame in frames[1:]:
            session.push(frame)
        while session.scan.summary.frames < len(frames):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        listed = session.status(refresh=False)
        assert listed["stale_frames"] == 2 and listed["mean_confidence"] == first
        assert listed["frames_integrated"] == 3  # the counters are current
    reference = ScanSession(voxel_size=0.01)
    for frame in frames:
        reference.add_frame(frame)
    reference.cloud.refresh()
    own = session.status()
    assert own["stale_frames"] == 0
    assert own["mean_confidence"] == pytest.approx(reference.cloud.mean_confidence, abs=1e-6)
    assert own["mean_confidence"] != first
    session.stop()
    session.wait(30)
