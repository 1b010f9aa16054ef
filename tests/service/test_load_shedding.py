"""Graceful load: a push session whose fusion falls behind fuses frames at a coarser pixel stride before it refuses
any, journals each frame's stride, and a restart fuses every frame as it was fused."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import ScanSession
from service.sessions import SessionBusy, SessionManager
from service.sessions.limits import SessionLimits, shed_stride
from tests.utils.server import as_the_server_sees_it

pytestmark = pytest.mark.timeout(300)


def test_the_stride_coarsens_with_the_frames_waiting() -> None:
    strides = [shed_stride(waiting, 8, base=1, most=4) for waiting in range(8)]
    assert strides == [1, 2, 4, 4, 4, 4, 4, 4]
    assert [shed_stride(waiting, 8, base=2, most=4) for waiting in (0, 1, 2)] == [2, 4, 4]
    assert [shed_stride(waiting, 16, base=1, most=4) for waiting in (0, 1, 3, 4)] == [1, 2, 2, 4]
    assert [shed_stride(waiting, 8, base=1, most=1) for waiting in (0, 7)] == [1, 1]  # shedding off
    assert shed_stride(7, 8, base=3, most=2) == 3  # never finer than the session's own stride
    with pytest.raises(ValueError, match="max_shed_stride"):
        SessionLimits(max_shed_stride=0)


def _wait_until(predicate: Any, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("the session did not get there in time")
        time.sleep(0.02)


def test_a_session_behind_sheds_resolution_journals_it_and_restores_the_same_cloud(tmp_path: Path) -> None:
    frames = [as_the_server_sees_it(f) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING))][:9]
    data = tmp_path / "data"
    manager = SessionManager(queue_size=8, region_options={}, points_options={}, data_dir=data)
    session = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    fused: dict[int, int] = {}
    session.listeners.append(lambda event: fused.__setitem__(event["seq"], event["stride"]))
    cloud_lock = session.scan.cloud._lock
    with cloud_lock:  # fusion stalls in the first frame's integration: the frames pushed meanwhile wait
        session.push(frames[0])
        _wait_until(lambda: session.queue_depth == 0)
        for frame in frames[1:]:
            session.push(frame)
        with pytest.raises(SessionBusy):  # 8 waiting: only now is a frame refused
            session.push(frames[0])
    _wait_until(lambda: session.status()["frames_integrated"] == len(frames))
    expected = {0: 1, **dict(zip(range(1, 9), [1, 2, 4, 4, 4, 4, 4, 4], strict=True))}
    by_seq = {int(f.seq): k for k, f in enumerate(frames)}
    assert {by_seq[seq]: stride for seq, stride in fused.items()} == expected
    status = session.status()
    assert status["strides"] == {"1": 2, "2": 1, "4": 6} and status["stride"] == 4

    records = [json.loads(line) for line in (data / "sessions" / session.id / "frames.jsonl").read_text().splitlines()]
    assert [r.get("stride") for r in records] == [None, None, 2, 4, 4, 4, 4, 4, 4]

    # the reference: the raw frames fused at the strides the live session used, in one ScanSession
    reference = ScanSession(voxel_size=0.01)
    for k, frame in enumerate(frames):
        reference.add_frame(frame, stride=expected[k])
    truth = reference.snapshot()
    assert session.scan.summary.points == reference.summary.points
    assert reference.summary.points < 9 * reference.add_frame(frames[0]).points  # coarser frames gave fewer points

    [restored] = SessionManager(queue_size=8, region_options={}, points_options={}, data_dir=data).restore()
    _wait_until(lambda: restored.status()["frames_integrated"] == len(frames))
    assert restored.status()["strides"] == {"1": 2, "2": 1, "4": 6}
    again = restored.snapshot()
    assert np.array_equal(again.keys, truth.keys)
    np.testing.assert_allclose(again.fidelity, truth.fidelity, rtol=1e-9)
    np.testing.assert_allclose(again.positions, truth.positions, rtol=0, atol=1e-9)
