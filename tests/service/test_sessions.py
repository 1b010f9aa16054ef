"""SessionManager without HTTP: a live source that goes away is reopened; a full queue says so."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

import service.sessions.session
from ingest import DepthFrame, DeviceDisconnectedError, register_source
from ingest.sources.synthetic import open_synthetic
from service.sessions import SessionBusy, SessionManager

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
