"""Graceful load: a push session whose fusion falls behind fuses frames at a coarser pixel stride before it refuses
any, journals each frame's stride, and a restart fuses every frame as it was fused."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import ScanSession
from service.sessions import SessionBusy, SessionManager
from service.sessions.limits import SessionLimits, expected_seconds, shed_stride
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


def test_the_stride_coarsens_when_a_frame_would_be_fused_late() -> None:
    """Given how long the session's frames took at each stride, a frame with frames ahead of it is fused at the
    finest stride at which it is expected fused within the latency (the queue's rule is the floor)."""
    seconds = {1: 0.07, 2: 0.02, 4: 0.006}

    def stride(waiting: int, backlog_s: float, *, fusing: bool = True, most: int = 4, base: int = 1) -> int:
        return shed_stride(waiting, 8, base=base, most=most, fusing=fusing, backlog_s=backlog_s, seconds=seconds,
                           latency_s=0.15)  # fmt: skip

    assert stride(0, 0.0, fusing=False) == 1  # nothing ahead: the session's own stride, whatever the times
    assert stride(0, 0.05) == 1  # 0.05 + 0.07 <= 0.15
    assert stride(0, 0.10) == 2  # 0.10 + 0.07 > 0.15 >= 0.10 + 0.02
    assert stride(0, 0.14) == 4  # 0.14 + 0.02 > 0.15 >= 0.14 + 0.006
    assert stride(0, 0.0) == 1  # the frame ahead overran its time: it may end any moment
    assert stride(0, 0.30) == 4  # none in time: the coarsest
    assert stride(1, 0.0) == 2  # never finer than the queue's rule (a frame waiting)
    assert stride(0, 0.30, most=2) == 2 and stride(0, 0.30, most=1) == 1  # never coarser than most
    # past 4x when most allows: 0.148 + 0.006 > 0.15 >= 0.148 + 0.006 / 4 (8 untimed: 4's time by its pixels)
    assert stride(0, 0.148, most=8) == 8 and stride(0, 0.14, most=8) == 4 and stride(0, 0.30, most=16) == 16
    assert stride(0, 0.30, most=6) == 6 and stride(0, 0.30, most=8, base=2) == 8  # capped at most
    assert stride(0, 0.10, base=2) == 2 and stride(0, 0.14, base=2) == 4  # multiples of the session's stride
    assert shed_stride(0, 8, base=1, most=4, fusing=True, backlog_s=0.3, seconds={}, latency_s=0.15) == 1  # no times
    # nothing ahead, but the frame alone would take longer than idle_latency_s: the finest stride within it
    idle = [shed_stride(0, 8, base=1, most=4, seconds=seconds, idle_latency_s=budget) for budget in (0.1, 0.05, 0.01)]
    assert idle == [1, 2, 4] and shed_stride(0, 8, base=1, most=4, seconds=seconds, idle_latency_s=0.001) == 4
    assert shed_stride(1, 8, base=1, most=4, fusing=True, seconds=seconds, latency_s=1.0, idle_latency_s=0.01) == 2
    # a stride not timed yet is expected to take the nearest timed one's time, scaled by its pixels (1 / stride^2)
    assert expected_seconds(2, {1: 0.08}) == pytest.approx(0.02)
    assert expected_seconds(1, {4: 0.006, 8: 0.002}) == pytest.approx(0.096)
    assert expected_seconds(4, {1: 0.08, 2: 0.03}) == pytest.approx(0.0075)  # from 2, the nearer
    assert expected_seconds(2, {}) == 0.0
    with pytest.raises(ValueError, match="shed_latency_s"):
        SessionLimits(shed_latency_s=0)
    with pytest.raises(ValueError, match="shed_idle_latency_s"):
        SessionLimits(shed_idle_latency_s=-1.0)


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
        _wait_until(lambda: session._fusing is not None)  # taken by the worker: being fused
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


def test_frames_behind_a_slow_one_shed_by_the_sessions_own_times_which_its_next_session_starts_from() -> None:
    """A session times its frames at each stride (status ``fuse_ms``); a frame pushed while one is being fused is
    coarsened when, by those times, it would be fused later than ``shed_latency_s`` (here: any frame behind
    another), where the queue alone would fuse it at full resolution. The station's next session starts from
    these times, so its first frames shed too; another station's does not."""
    frames = [as_the_server_sees_it(f) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING))][:8]
    # the coarsest: 4; a frame with nothing ahead at full resolution however long it takes (tested below)
    limits = SessionLimits(shed_latency_s=1e-6, max_shed_stride=4, shed_idle_latency_s=math.inf)
    manager = SessionManager(queue_size=8, region_options={}, points_options={}, limits=limits)
    first = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    assert first.fuse_seconds == {}
    for count, frame in enumerate(frames[:2], start=1):  # one at a time: nothing ahead, full resolution
        assert first.push(frame) == 1
        _wait_until(lambda count=count: first.status()["frames_integrated"] == count)
    timed = first.status()["fuse_ms"]
    assert list(timed) == ["1"] and timed["1"] > 0

    def behind_a_stalled_frame(session: Any) -> list[int]:
        """The strides of 3 frames pushed while the first of 4 is held in its integration."""
        with session.scan.cloud._lock:
            strides = [session.push(frames[2])]
            _wait_until(lambda: session._fusing is not None)  # taken by the worker: being fused
            strides += [session.push(frame) for frame in frames[3:6]]
        return strides

    assert behind_a_stalled_frame(first) == [1, 4, 4, 4]  # the queue's rule alone: [1, 1, 2, 4]
    _wait_until(lambda: first.status()["frames_integrated"] == 6)
    assert first.status()["strides"] == {"1": 3, "4": 3}
    assert set(first.status()["fuse_ms"]) == {"1", "4"}

    again = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    assert again.fuse_seconds == first.fuse_seconds and again.fuse_seconds is not first.fuse_seconds
    assert behind_a_stalled_frame(again) == [1, 4, 4, 4]  # from its first frames on
    other = manager.create(station="t", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    assert other.fuse_seconds == {} and behind_a_stalled_frame(other) == [1, 1, 2, 4]  # untimed: the queue's rule
    for session in (first, again, other):
        session.stop()
        session.wait(60)


def test_an_idle_session_sheds_a_frame_too_slow_alone_and_comes_back_to_full_resolution_by_its_recent_times() -> None:
    """A frame with nothing ahead is fused coarser when, by the session's times, it would take longer than
    ``shed_idle_latency_s`` at full resolution: here 20 s at stride 1, as a station's last session under load may
    leave it, so 5 s at 2 and 1.25 s at 4 against 2 s: stride 4. Once a frame was fused at 4, stride 1 is judged by
    that frame's time scaled by its pixels (16x: well under 2 s), not by the old figure, which only a frame at
    stride 1 would update: the next frame is at full resolution again."""
    frames = [as_the_server_sees_it(f) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING))][:2]
    limits = SessionLimits(max_shed_stride=4, shed_idle_latency_s=2.0)
    manager = SessionManager(queue_size=8, region_options={}, points_options={}, limits=limits)
    session = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    session.fuse_seconds[1] = 20.0
    assert session.push(frames[0]) == 4
    _wait_until(lambda: session.status()["frames_integrated"] == 1)
    assert 16 * session.fuse_seconds[4] < 2.0  # the premise: a stride-4 frame here takes < 125 ms
    assert session.push(frames[1]) == 1
    _wait_until(lambda: session.status()["frames_integrated"] == 2)
    assert session.status()["strides"] == {"1": 1, "4": 1} and session.fuse_seconds[1] < 20.0
    session.stop()
    session.wait(60)


def test_whatever_waits_a_frame_is_fused_no_finer_than_its_cameras_interval_allows() -> None:
    """frame_budget_s: the finest stride whose recent time fits it, as a floor under the queue's and the latency
    rules (the coarsest when none fits)."""
    seconds = {1: 0.07, 2: 0.02, 4: 0.006}

    def stride(budget: float, waiting: int = 0, **rules: Any) -> int:
        return shed_stride(waiting, 8, base=1, most=4, seconds=seconds, frame_budget_s=budget, **rules)

    assert [stride(b) for b in (math.inf, 0.1, 0.07, 0.05, 0.02, 0.01, 0.001)] == [1, 1, 1, 2, 2, 4, 4]
    assert stride(0.05, waiting=3) == 4  # the queue's rule above it (a quarter of the queue waiting)
    assert stride(0.1, fusing=True, backlog_s=0.14, latency_s=0.15) == 4  # the latency rule above it
    assert stride(0.05, idle_latency_s=0.01) == 4 and stride(0.01, idle_latency_s=1.0) == 4
    assert shed_stride(0, 8, base=1, most=4, seconds={}, frame_budget_s=0.001) == 1  # no times yet: no floor
    with pytest.raises(ValueError, match="shed_frame_share"):
        SessionLimits(shed_frame_share=-0.5)


def test_a_sessions_frame_budget_is_its_cameras_interval_with_the_frames_its_station_dropped() -> None:
    """With shed_frame_share, the budget is that share of the camera's frame interval: the time over the sequence
    numbers its last frames spanned, by their timestamps, so frames a station dropped (gaps) count as the
    camera's; a number or timestamp not above the last's (another source, a frame sent again) starts over."""
    limits = SessionLimits(shed_frame_share=0.5)
    manager = SessionManager(queue_size=8, region_options={}, points_options={}, limits=limits)
    session = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)

    def budget(seqs: list[int], first_s: float, every_s: float) -> float:
        """The budget the session gives the last of frames ``seqs`` stamped from ``first_s``, ``every_s`` apart."""
        return [session._frame_budget_s(seq, first_s + k * every_s) for k, seq in enumerate(seqs)][-1]

    assert budget(list(range(1000, 1008)), 100.0, 0.04) == pytest.approx(0.5 * 0.04)  # every camera frame came
    assert budget(list(range(500, 516, 2)), 200.0, 0.04) == pytest.approx(0.5 * 0.02)  # every other one
    assert budget(list(range(600, 616)), 150.0, 0.04) == pytest.approx(0.5 * 0.04)  # a clock that went back
    assert budget(list(range(1, 4)), 900.0, 0.04) == math.inf  # too few frames to tell
    assert session.status()["camera_interval_ms"] is None  # and the status says nothing of it
    session.stop()
    session.wait(60)


@pytest.mark.parametrize("share", [0.0, 1.0])
def test_frames_from_a_camera_faster_than_the_session_fuses_are_fused_at_the_coarsest_stride(share: float) -> None:
    """Frames pushed with sequence numbers 100 apart as fast as they can be (a camera ~100 times faster than the
    session's recent times allow at any stride): with shed_frame_share 1 each is fused at the coarsest stride once
    four have come; off (0), the queue's rule alone keeps them finer. The latency and idle rules are off."""
    frames = [as_the_server_sees_it(f) for f in open_source("recording", path=sample_path(DEFAULT_RECORDING))][:6]
    limits = SessionLimits(max_shed_stride=4, shed_latency_s=1e9, shed_idle_latency_s=math.inf, shed_frame_share=share)
    manager = SessionManager(queue_size=64, region_options={}, points_options={}, limits=limits)
    session = manager.create(station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    session.fuse_seconds.update({1: 0.2, 2: 0.05, 4: 0.0125})
    strides = [session.push(dataclasses.replace(frame, seq=100 * k)) for k, frame in enumerate(frames)]
    if share:
        assert strides[3:] == [4, 4, 4]
    else:
        assert max(strides) <= 2
    # the status tells the camera's interval either way: the frames' time over their sequence numbers
    expected_ms = 1000 * (frames[-1].timestamp - frames[0].timestamp) / (100 * (len(frames) - 1))
    assert session.status()["camera_interval_ms"] == pytest.approx(expected_ms, abs=0.01)
    _wait_until(lambda: session.status()["frames_integrated"] == len(frames))
    session.stop()
    session.wait(60)
