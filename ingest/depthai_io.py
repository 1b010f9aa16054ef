"""DepthAI messages and calibration <-> scanfuse frames. Everything here runs without a device.

The live OAK source (``ingest.sources.oak``) only builds the device pipeline; the frames it takes from the
device queues go through ``frames_from_queues`` below, which the tests drive with DepthAI's own host-side
nodes (ReplayMessage in a host-only pipeline).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import depthai as dai
import numpy as np
from numpy.typing import NDArray

from ingest.errors import CalibrationError, DeviceDisconnectedError, FrameError
from ingest.frames import DepthFrame
from ingest.images import depth_units_to_metres
from ingest.imu import GyroSamples, gyro_from_imudata
from ingest.noise import NoiseModel, StereoNoise

FloatArray = NDArray[np.float64]

# DepthAI depth is RAW16 in millimetres by default (StereoDepthConfig.getDepthUnit()).
DEFAULT_DEPTH_UNIT_M = 0.001


def load_calibration(path: Path, *, text: str | None = None) -> dai.CalibrationHandler:
    """A DepthAI calibration.json (EepromData) as a CalibrationHandler; CalibrationError if unusable."""
    try:
        data = json.loads(path.read_text() if text is None else text)
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read the calibration: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"{path}: the calibration is not valid JSON: {exc}") from None
    if not isinstance(data, dict) or not data.get("cameraData"):
        raise CalibrationError(f"{path}: not a DepthAI calibration (no 'cameraData' entries)")
    try:
        return dai.CalibrationHandler.fromJson(data)
    except RuntimeError as exc:
        raise CalibrationError(f"{path}: DepthAI rejected the calibration: {exc}") from None


def calibration_for_intrinsics(
    *, K: FloatArray, width: int, height: int, board: str, socket: dai.CameraBoardSocket = dai.CameraBoardSocket.CAM_A
) -> dai.CalibrationHandler:
    """A DepthAI calibration holding one pinhole camera, for recordings converted from other sensors."""
    calib = dai.CalibrationHandler()
    calib.setCameraIntrinsics(socket, np.asarray(K, dtype=np.float64).tolist(), dai.Size2f(width, height))
    calib.setCameraType(socket, dai.CameraModel.Perspective)
    calib.setDistortionCoefficients(socket, [0.0] * 14)
    calib.setBoardInfo(board, "scanfuse-convert")
    return calib


def stereo_noise_from_calibration(
    calib: dai.CalibrationHandler,
    *,
    subpixel: bool,
    fractional_bits: int,
    sigma_matching_px: float | None = None,
    where: str = "calibration",
) -> StereoNoise:
    """Stereo noise model with the *calibrated* baseline of the stereo pair (not the 7.5 cm design value)."""
    try:
        left, right = calib.getStereoLeftCameraId(), calib.getStereoRightCameraId()
        baseline = calib.getBaselineDistance(right, left, useSpecTranslation=False, unit=dai.LengthUnit.METER)
    except RuntimeError as exc:
        raise CalibrationError(f"{where}: no stereo pair with extrinsics to take the baseline from: {exc}") from None
    baseline = abs(float(baseline))
    if not (math.isfinite(baseline) and baseline > 0):
        raise CalibrationError(f"{where}: the stereo baseline is {baseline} m; the calibration lacks extrinsics")
    options: dict[str, Any] = {}
    if sigma_matching_px is not None:
        options["sigma_matching_px"] = sigma_matching_px
    return StereoNoise.from_stereo_settings(
        baseline_m=baseline, subpixel=subpixel, fractional_bits=fractional_bits, **options
    )


def make_imgframe(
    raw: NDArray[np.uint16], *, K: FloatArray, timestamp: float, seq: int, socket: dai.CameraBoardSocket
) -> dai.ImgFrame:
    """A RAW16 dai.ImgFrame with intrinsics in its ImgTransformation, as StereoDepth emits them."""
    height, width = raw.shape
    frame = dai.ImgFrame()
    frame.setCvFrame(np.ascontiguousarray(raw), dai.ImgFrame.Type.RAW16)
    stamp = datetime.timedelta(seconds=timestamp)
    frame.setTimestamp(stamp)
    frame.setTimestampDevice(stamp)
    frame.setSequenceNum(int(seq))
    frame.setInstanceNum(int(socket))
    transformation = dai.ImgTransformation(width, height, np.asarray(K, dtype=np.float64).tolist())
    transformation.setExtrinsics(dai.Extrinsics(np.eye(3).tolist(), dai.Point3f(0, 0, 0), socket))
    frame.setTransformation(transformation)
    return frame


def depth_frame_from_imgframe(
    message: dai.ImgFrame,
    *,
    noise: NoiseModel,
    sensor_id: str,
    unit_m: float = DEFAULT_DEPTH_UNIT_M,
    pose: FloatArray | None = None,
    confidence: NDArray[np.uint8] | None = None,
) -> DepthFrame:
    """A DepthFrame from a RAW16 dai.ImgFrame (StereoDepth.depth, or ReplayMessage of a recording)."""
    seq = int(message.getSequenceNum())
    if message.getType() != dai.ImgFrame.Type.RAW16:
        raise FrameError(f"{sensor_id} frame #{seq}: depth must be RAW16, got {message.getType().name}")
    raw = np.asarray(message.getFrame())
    transformation = message.getTransformation()
    K = np.asarray(transformation.getIntrinsicMatrix(), dtype=np.float64)  # type: ignore[no-untyped-call]
    width, height = transformation.getSize()
    if (height, width) != raw.shape:
        raise FrameError(
            f"{sensor_id} frame #{seq}: intrinsics are for {width}x{height} but the depth image is "
            f"{raw.shape[1]}x{raw.shape[0]}"
        )
    distortion = np.asarray(transformation.getDistortionCoefficients(), dtype=np.float64)
    return DepthFrame(
        depth=depth_units_to_metres(raw, metres_per_unit=unit_m),
        K=K,
        pose=pose,
        timestamp=message.getTimestamp().total_seconds(),
        seq=seq,
        sensor_id=sensor_id,
        noise=noise,
        distortion=distortion if distortion.size and np.any(distortion) else None,
        confidence=confidence,
    )


def frames_from_queues(
    depth_queue: dai.MessageQueue,
    *,
    is_running: Callable[[], bool],
    noise: NoiseModel,
    sensor_id: str,
    confidence_queue: dai.MessageQueue | None = None,
    unit_m: float = DEFAULT_DEPTH_UNIT_M,
    frame_timeout_s: float = 3.0,
    end_is_error: bool = True,
    imu_queue: dai.MessageQueue | None = None,
    rotation_camera_imu: NDArray[np.float64] | None = None,
) -> Iterator[DepthFrame]:
    """Depth frames from a DepthAI output queue until the pipeline stops.

    A pipeline that stops, a queue that raises (device unplugged) or no frame for ``frame_timeout_s``
    raise DeviceDisconnectedError when ``end_is_error`` (a live camera never ends on its own); with
    ``end_is_error=False`` (a replay) the stream just ends once the queue is drained.
    Confidence maps are paired with depth by sequence number. With an ``imu_queue`` (IMUData), each frame gets
    the gyroscope samples up to its timestamp that came since the frame before it (and the last one before that),
    rotated into the camera frame by ``rotation_camera_imu`` (default identity): ``DepthFrame.gyro``.
    """
    pending_confidence: dict[int, NDArray[np.uint8]] = {}
    gyro = GyroSamples.empty()
    imu_rotation = np.eye(3) if rotation_camera_imu is None else rotation_camera_imu
    last_frame = time.monotonic()
    poll = datetime.timedelta(milliseconds=50)
    while True:
        try:
            message = depth_queue.get(poll)
            if confidence_queue is not None:
                for conf in confidence_queue.tryGetAll():
                    if isinstance(conf, dai.ImgFrame):
                        pending_confidence[int(conf.getSequenceNum())] = np.asarray(conf.getFrame())
        except dai.MessageQueue.QueueException:
            # The pipeline closed its queues: it stopped (end of a replay) or the device went away.
            if end_is_error:
                raise DeviceDisconnectedError(f"{sensor_id}: the device pipeline stopped; no more frames") from None
            return
        except RuntimeError as exc:
            raise DeviceDisconnectedError(f"{sensor_id}: lost the device: {exc}") from None
        if message is None:
            stopped = not is_running()
            if stopped and not depth_queue.has():
                if end_is_error:
                    raise DeviceDisconnectedError(f"{sensor_id}: the device pipeline stopped; no more frames")
                return
            if time.monotonic() - last_frame > frame_timeout_s:
                raise DeviceDisconnectedError(
                    f"{sensor_id}: no depth frame for {frame_timeout_s:.1f} s; the device stopped responding"
                )
            continue
        if not isinstance(message, dai.ImgFrame):
            raise FrameError(f"{sensor_id}: expected depth ImgFrame messages, got {type(message).__name__}")
        last_frame = time.monotonic()
        seq = int(message.getSequenceNum())
        confidence = pending_confidence.pop(seq, None)
        for stale in [s for s in pending_confidence if s < seq]:
            del pending_confidence[stale]
        frame = depth_frame_from_imgframe(
            message, noise=noise, sensor_id=sensor_id, unit_m=unit_m, confidence=confidence
        )
        if imu_queue is not None:
            gyro = gyro.joined(gyro_from_imudata(imu_queue.tryGetAll(), rotation_camera_imu=imu_rotation))
            upto = int(np.searchsorted(gyro.timestamps, frame.timestamp, side="right"))
            mine = GyroSamples(gyro.timestamps[:upto], gyro.rates[:upto])
            frame = dataclasses.replace(frame, gyro=mine)
            gyro = gyro.since(frame.timestamp)  # the rest, and the rate at the frame's time
        yield frame
