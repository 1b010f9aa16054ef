"""Everything behind the OAK device queue, driven by DepthAI's host-side nodes; and `scanfuse devices`."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import depthai as dai
import numpy as np
import pytest

from ingest import DeviceDisconnectedError, StereoNoise
from ingest.depthai_io import frames_from_queues, make_imgframe
from ingest.images import depth_units_to_metres
from tests.utils.recordings import K, raw_frames, record_with_depthai, stereo_calibration

pytestmark = pytest.mark.timeout(60)
NOISE = StereoNoise(baseline_m=0.075, sigma_disparity_px=0.1)


def replay_pipeline(recording: Path) -> tuple[dai.Pipeline, dai.MessageQueue]:
    pipeline = dai.Pipeline(False)
    replay = pipeline.create(dai.node.ReplayMessage)
    replay.setReplayFile(str(recording / "depth.mcap"))
    replay.setFps(100.0)
    replay.setLoop(False)
    queue = replay.out.createOutputQueue(maxSize=32, blocking=True)
    return pipeline, queue


@pytest.fixture
def recording(tmp_path: Path, rng: np.random.Generator) -> tuple[Path, list[np.ndarray]]:
    raws = raw_frames(5, rng)
    messages = [
        make_imgframe(raw, K=K, timestamp=i / 30, seq=i, socket=dai.CameraBoardSocket.CAM_C)
        for i, raw in enumerate(raws)
    ]
    return record_with_depthai(tmp_path / "rec", messages, stereo_calibration()), raws


def test_a_replayed_stream_ends_cleanly_when_the_end_is_expected(recording: tuple[Path, list[np.ndarray]]) -> None:
    folder, raws = recording
    pipeline, queue = replay_pipeline(folder)
    with pipeline:
        pipeline.start()
        frames = list(
            frames_from_queues(
                queue, is_running=pipeline.isRunning, noise=NOISE, sensor_id="oak-test", end_is_error=False
            )
        )
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    for frame, raw in zip(frames, raws, strict=True):
        assert np.array_equal(frame.depth, depth_units_to_metres(raw, metres_per_unit=0.001))
        assert np.array_equal(frame.K, K) and frame.noise is NOISE and frame.sensor_id == "oak-test"


def test_a_live_stream_whose_pipeline_stops_raises_device_disconnected(
    recording: tuple[Path, list[np.ndarray]],
) -> None:
    folder, _ = recording
    pipeline, queue = replay_pipeline(folder)
    seen = []
    with pipeline:
        pipeline.start()
        with pytest.raises(DeviceDisconnectedError, match="pipeline stopped"):
            for frame in frames_from_queues(queue, is_running=pipeline.isRunning, noise=NOISE, sensor_id="oak-test"):
                seen.append(frame.seq)
    assert seen == [0, 1, 2, 3, 4]  # every frame delivered before the end was reported


def test_a_silent_device_times_out_instead_of_hanging(rng: np.random.Generator) -> None:
    depth_queue = dai.MessageQueue("test", 8)
    depth_queue.send(
        make_imgframe(raw_frames(1, rng)[0], K=K, timestamp=0.0, seq=0, socket=dai.CameraBoardSocket.CAM_C)
    )
    start = time.monotonic()
    frames = frames_from_queues(depth_queue, is_running=lambda: True, noise=NOISE, sensor_id="oak", frame_timeout_s=0.5)
    assert next(frames).seq == 0
    with pytest.raises(DeviceDisconnectedError, match=r"no depth frame for 0.5 s"):
        next(frames)
    assert time.monotonic() - start < 5


def test_confidence_maps_are_paired_by_sequence_number(rng: np.random.Generator) -> None:
    depth_queue, confidence_queue = dai.MessageQueue("test", 8), dai.MessageQueue("test", 8)
    for seq in (3, 4):
        confidence = dai.ImgFrame()
        confidence.setCvFrame(np.full((400, 640), 10 * seq, np.uint8), dai.ImgFrame.Type.RAW8)
        confidence.setSequenceNum(seq)
        confidence_queue.send(confidence)
    for seq in (3, 4, 5):
        depth_queue.send(
            make_imgframe(raw_frames(1, rng)[0], K=K, timestamp=seq / 30, seq=seq, socket=dai.CameraBoardSocket.CAM_C)
        )
    running = iter([True, True, True, False, False, False])
    frames = list(
        frames_from_queues(
            depth_queue,
            confidence_queue=confidence_queue,
            is_running=lambda: next(running, False),
            noise=NOISE,
            sensor_id="oak",
            end_is_error=False,
        )
    )
    assert [f.seq for f in frames] == [3, 4, 5]
    assert frames[0].confidence is not None and int(frames[0].confidence[0, 0]) == 30
    assert frames[1].confidence is not None and int(frames[1].confidence[0, 0]) == 40
    assert frames[2].confidence is None


def test_scanfuse_devices_without_a_device_says_so_and_fails() -> None:
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    start = time.monotonic()
    result = subprocess.run([script, "devices"], capture_output=True, text=True, timeout=30, check=False)
    assert result.returncode == 1
    assert "no OAK device found" in result.stderr
    assert time.monotonic() - start < 10
    result = subprocess.run(
        [script, "record", "--out", "unused", "--frames", "1"], capture_output=True, text=True, timeout=30, check=False
    )
    assert result.returncode == 1 and "no OAK device found" in result.stderr
