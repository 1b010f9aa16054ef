"""Recordings made the way an OAK station makes them (DepthAI's RecordMessage, host-only), and raw frames."""

from __future__ import annotations

import datetime
import time
from pathlib import Path

import depthai as dai
import numpy as np

from ingest import DepthFrame, StructuredLightNoise
from ingest.images import depth_units_to_metres
from ingest.recording import CALIBRATION, DEPTH_STREAM

K = np.array([[400.0, 0, 320], [0, 400.0, 200], [0, 0, 1]])


def stereo_calibration(calibrated_cm: float = 7.4, design_cm: float = 7.5) -> dai.CalibrationHandler:
    """An OAK-like calibration whose calibrated baseline differs from the design value, as on real devices."""
    calib = dai.CalibrationHandler()
    for socket in (dai.CameraBoardSocket.CAM_B, dai.CameraBoardSocket.CAM_C):
        calib.setCameraIntrinsics(socket, K.tolist(), dai.Size2f(640, 400))
        calib.setCameraType(socket, dai.CameraModel.Perspective)
        calib.setDistortionCoefficients(socket, [0.0] * 14)
    eye = np.eye(3).tolist()
    calib.setCameraExtrinsics(
        dai.CameraBoardSocket.CAM_B, dai.CameraBoardSocket.CAM_C, eye, [-calibrated_cm, 0, 0], [-design_cm, 0, 0]
    )
    calib.setStereoLeft(dai.CameraBoardSocket.CAM_B, eye)
    calib.setStereoRight(dai.CameraBoardSocket.CAM_C, eye)
    calib.setBoardInfo("test-board", "r0")
    return calib


def raw_frames(count: int, rng: np.random.Generator, shape: tuple[int, int] = (400, 640)) -> list[np.ndarray]:
    frames = []
    for _ in range(count):
        raw = rng.integers(300, 6000, shape).astype(np.uint16)
        raw[rng.random(shape) < 0.1] = 0
        frames.append(raw)
    return frames


def frame_from_raw(
    raw: np.ndarray, *, seq: int, timestamp: float, pose: np.ndarray | None = None, k: np.ndarray = K
) -> DepthFrame:
    depth = depth_units_to_metres(raw, metres_per_unit=0.001)
    return DepthFrame(
        depth=depth, K=k, pose=pose, timestamp=timestamp, seq=seq, sensor_id="x", noise=StructuredLightNoise()
    )


def record_with_depthai(folder: Path, messages: list[dai.ImgFrame], calib: dai.CalibrationHandler | None) -> Path:
    """A recording made the way an OAK station makes one: RecordMessage in a pipeline, plus calibration.json."""
    folder.mkdir(parents=True, exist_ok=True)
    with dai.Pipeline(False) as pipeline:
        recorder = pipeline.create(dai.node.RecordMessage)
        recorder.setRecordFile(folder / DEPTH_STREAM)
        queue = recorder.input.createInputQueue(maxSize=len(messages) + 1, blocking=True)
        pipeline.start()
        for message in messages:
            queue.send(message)
        recorder.setLogLevel(dai.LogLevel.OFF)
        queue.send(dai.Buffer())  # an unsupported message stops the recorder after everything before it
        while pipeline.isRunning():
            time.sleep(0.01)
    if calib is not None:
        calib.eepromToJsonFile(str(folder / CALIBRATION))
    return folder


def imu_messages(times: np.ndarray, rates: np.ndarray, *, per_message: int = 4) -> list[dai.IMUData]:
    """DepthAI IMUData messages carrying gyroscope reports (rad/s, the IMU's axes) at ``times`` (seconds), a few
    reports per message as an OAK batches them."""
    messages = []
    for first in range(0, len(times), per_message):
        packets = []
        for k in range(first, min(first + per_message, len(times))):
            report = dai.IMUReportGyroscope()
            report.x, report.y, report.z = (float(v) for v in rates[k])
            whole, fraction = divmod(float(times[k]), 1.0)
            stamp = report.timestamp
            stamp.sec, stamp.nsec = int(whole), round(fraction * 1e9)
            report.timestamp = stamp
            report.tsDevice = stamp
            report.sequence = k
            packet = dai.IMUPacket()
            packet.gyroscope = report
            packets.append(packet)
        message = dai.IMUData()
        message.packets = packets
        last = datetime.timedelta(seconds=float(times[min(first + per_message, len(times)) - 1]))
        message.setTimestamp(last)
        message.setTimestampDevice(last)
        message.setSequenceNum(first // per_message)
        messages.append(message)
    return messages
