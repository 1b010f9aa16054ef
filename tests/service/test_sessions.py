"""SessionManager without HTTP: a live source that goes away is reopened; a full queue says so."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import service.sessions.session
from ingest import DepthFrame, DeviceDisconnectedError, register_source
from ingest.sources.synthetic import open_synthetic
from service.sessions import SessionBusy, SessionClosed, SessionManager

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
