"""ScanSession: frames without poses are tracked against the fused cloud; failures are rejected. Work run at a
lower priority."""

from __future__ import annotations

import dataclasses
import os
import sys
import threading

import numpy as np
import pytest

from ingest import DepthFrame, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import ScanSession, run_at_lower_priority

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def frames() -> list[DepthFrame]:
    return [f for f in open_source("recording", path=sample_path(DEFAULT_RECORDING)) if f.seq in (0, 2, 4, 6, 400)]


def test_frames_without_poses_are_tracked_and_a_frame_that_cannot_register_is_rejected(
    frames: list[DepthFrame],
) -> None:
    session = ScanSession(voxel_size=0.01, points_options={"stride": 2, "max_depth_m": 4.0})
    outcomes = [session.add_frame(dataclasses.replace(f, pose=None)) for f in frames[:4]]
    assert all(o.accepted for o in outcomes), [o.reason for o in outcomes]
    # the first frame defines the world: poses found are relative to it; compare with the recorded motion
    pose = session._pose
    assert pose is not None
    truth = np.linalg.inv(frames[0].pose) @ frames[3].pose  # type: ignore[operator]
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.02
    cells, observations = session.cloud.cells, int(session.snapshot().count.sum())

    far = session.add_frame(dataclasses.replace(frames[4], pose=None))  # seq 400 barely overlaps seq 0-6
    assert not far.accepted and far.reason.startswith("tracking lost: inlier ratio") and far.tracking == "lost"
    assert session.summary.frames == 5 and session.summary.frames_rejected == 1
    assert session.summary.rejected[0].seq == 400
    assert int(session.snapshot().count.sum()) == observations and session.cloud.cells == cells  # never fused


@pytest.mark.skipif(sys.platform != "linux", reason="per-thread niceness is Linux's")
def test_work_at_lower_priority_runs_niced_on_its_own_thread_and_hands_back_its_result_or_error() -> None:
    def niceness() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    before = niceness()
    assert run_at_lower_priority(niceness, niceness=7, name="niced") == max(7, before)
    assert niceness() == before  # the caller's own priority is untouched
    with pytest.raises(ZeroDivisionError):
        run_at_lower_priority(lambda: 1 / 0, niceness=7, name="niced")
