"""An OAK's gyroscope: IMUData recorded with DepthAI's RecordMessage and replayed through its ReplayMessage (host
nodes, no device), turned into camera-frame rates, handed to each depth frame, and integrated."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import depthai as dai
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.poses import integrate_gyro
from ingest import FrameError, StereoNoise
from ingest.depthai_io import frames_from_queues, make_imgframe
from ingest.imu import GyroSamples, gyro_from_imudata
from tests.utils.recordings import K, imu_messages, raw_frames

pytestmark = pytest.mark.timeout(60)
NOISE = StereoNoise(baseline_m=0.075, sigma_disparity_px=0.1)
# an IMU mounted turned against the depth camera, as on an OAK board: R_camera_imu
CAMERA_FROM_IMU = Rotation.from_euler("xyz", [90.0, 0.0, -90.0], degrees=True).as_matrix()
RATE_CAMERA = np.array([0.2, -0.5, 1.0])  # rad/s about the camera's axes
TIMES = 1.0 + np.arange(40) / 200.0  # 200 Hz for 0.2 s


def recorded_and_replayed(folder: Path, messages: list[dai.IMUData]) -> list[dai.IMUData]:
    """The messages written by RecordMessage into imu.mcap, then read back by ReplayMessage."""
    path = folder / "imu.mcap"
    pipeline = dai.Pipeline(False)
    recorder = pipeline.create(dai.node.RecordMessage)
    recorder.setRecordFile(str(path))
    queue = recorder.input.createInputQueue()
    pipeline.start()
    for message in messages:
        queue.send(message)
    time.sleep(0.3)
    pipeline.stop()
    pipeline.wait()
    assert path.stat().st_size > 0

    pipeline = dai.Pipeline(False)
    replay = pipeline.create(dai.node.ReplayMessage)
    replay.setReplayFile(str(path))
    replay.setLoop(False)
    replay.setFps(200.0)
    out = replay.out.createOutputQueue(maxSize=256, blocking=True)
    replayed: list[dai.IMUData] = []
    with pipeline:
        pipeline.start()
        deadline = time.monotonic() + 20
        while len(replayed) < len(messages) and time.monotonic() < deadline:
            message = out.tryGet()
            if message is None:
                time.sleep(0.005)
            else:
                replayed.append(message)
    return replayed


def test_recorded_gyro_reports_replay_into_camera_frame_rates(tmp_path: Path) -> None:
    rates_imu = np.tile(CAMERA_FROM_IMU.T @ RATE_CAMERA, (len(TIMES), 1))  # what the IMU measures about its axes
    replayed = recorded_and_replayed(tmp_path, imu_messages(TIMES, rates_imu))
    assert len(replayed) == 10 and all(isinstance(m, dai.IMUData) for m in replayed)
    gyro = gyro_from_imudata(replayed, rotation_camera_imu=CAMERA_FROM_IMU)
    np.testing.assert_allclose(gyro.timestamps, TIMES, atol=1e-9)
    np.testing.assert_allclose(gyro.rates, np.tile(RATE_CAMERA, (len(TIMES), 1)), atol=1e-6)  # float32 reports


def test_each_depth_frame_gets_the_gyro_since_the_frame_before_and_they_integrate_to_the_true_turn() -> None:
    depth_queue, imu_queue = dai.MessageQueue("depth", 16), dai.MessageQueue("imu", 64)
    rates_imu = np.tile(CAMERA_FROM_IMU.T @ RATE_CAMERA, (len(TIMES), 1))
    for message in imu_messages(TIMES, rates_imu):
        imu_queue.send(message)
    frame_times = 1.0 + np.arange(6) / 30.0
    for seq, (stamp, raw) in enumerate(zip(frame_times, raw_frames(6, np.random.default_rng(0)), strict=True)):
        depth_queue.send(make_imgframe(raw, K=K, timestamp=float(stamp), seq=seq, socket=dai.CameraBoardSocket.CAM_C))
    running = iter([True] * 6)
    frames = list(
        frames_from_queues(
            depth_queue,
            imu_queue=imu_queue,
            rotation_camera_imu=CAMERA_FROM_IMU,
            is_running=lambda: next(running, False),
            noise=NOISE,
            sensor_id="oak",
            end_is_error=False,
        )
    )
    assert len(frames) == 6
    for before, frame in itertools.pairwise(frames):
        gyro = frame.gyro
        assert gyro is not None and gyro.timestamps[-1] <= frame.timestamp + 1e-9
        assert gyro.timestamps[0] <= before.timestamp + 1e-9 < gyro.timestamps[1]  # the rate at the frame before
        np.testing.assert_allclose(gyro.rates, np.tile(RATE_CAMERA, (len(gyro), 1)), atol=1e-6)
    # the camera's turn from frame 1 to frame 5 at a constant rate: exp(w T)
    samples = GyroSamples(np.zeros(0), np.zeros((0, 3)))
    for frame in frames[1:]:
        assert frame.gyro is not None
        samples = samples.joined(frame.gyro)
    turn = integrate_gyro(samples.timestamps, samples.rates, start=frames[1].timestamp, end=frames[5].timestamp)
    truth = Rotation.from_rotvec(RATE_CAMERA * (frames[5].timestamp - frames[1].timestamp)).as_matrix()
    np.testing.assert_allclose(turn, truth, atol=1e-6)


def test_the_integration_holds_each_rate_until_the_next_sample() -> None:
    times = np.array([0.0, 0.1, 0.2])
    rates = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 4.0]])
    turn = integrate_gyro(times, rates, start=0.05, end=0.25)  # 0.05 s at 1, 0.1 s at 2, 0.05 s at 4 rad/s
    assert Rotation.from_matrix(turn).as_rotvec()[2] == pytest.approx(0.05 + 0.2 + 0.2, abs=1e-12)
    with pytest.raises(ValueError, match="no gyroscope sample at or before"):
        integrate_gyro(times + 1.0, rates, start=0.0, end=0.5)


def test_bad_imu_input_is_named() -> None:
    with pytest.raises(FrameError, match="IMUData"):
        gyro_from_imudata([dai.ImgFrame()], rotation_camera_imu=np.eye(3))
    with pytest.raises(ValueError, match="rotation_camera_imu"):
        gyro_from_imudata([], rotation_camera_imu=np.ones((3, 3)))
    with pytest.raises(FrameError, match="must not decrease"):
        GyroSamples(np.array([1.0, 0.5]), np.zeros((2, 3)))
