"""``oak``: a live Luxonis OAK camera through DepthAI v3. The only module here that needs a device.

It builds the device pipeline (StereoDepth on CAM_B/CAM_C, subpixel and left-right check on,
auto-calibration off), reads the calibrated baseline and the stereo settings for the noise model, and
hands the output queues to ``ingest.depthai_io.frames_from_queues``, which the tests exercise with
DepthAI's host-side nodes. Keep it thin.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from ingest.errors import DeviceError, DeviceNotFoundError
from ingest.frames import DepthFrame
from ingest.sources import register_source

# Fail fast when no device answers instead of DepthAI's default ~12 s search.
os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", "3000")


@dataclass(frozen=True)
class DeviceSummary:
    device_id: str
    name: str
    state: str
    platform: str


def list_devices() -> list[DeviceSummary]:
    """Connected (or network-reachable) OAK devices; an empty list when there are none."""
    import depthai as dai

    try:
        infos = dai.Device.getAllAvailableDevices()
    except RuntimeError as exc:
        raise DeviceError(f"cannot search for OAK devices: {exc}") from None
    return [
        DeviceSummary(device_id=info.getDeviceId(), name=info.name, state=info.state.name, platform=info.platform.name)
        for info in infos
    ]


@dataclass(frozen=True)
class StereoSettings:
    resolution: tuple[int, int] = (640, 400)
    fps: float = 30.0
    preset: str = "ROBOTICS"
    fractional_bits: int = 5
    confidence_map: bool = True
    imu_rate_hz: int = 200  # gyroscope reports per second when the device has an IMU (0: not read)


def build_stereo_pipeline(settings: StereoSettings, *, device_id: str | None = None) -> tuple[Any, Any, Any, Any, Any]:
    """(pipeline, stereo node, depth queue, confidence queue or None, IMU queue or None) on a connected device."""
    import depthai as dai

    if not list_devices():
        raise DeviceNotFoundError("no OAK device found; connect one (USB3 or PoE) and check `scanfuse devices`")
    try:
        device = dai.Device(dai.DeviceInfo(device_id)) if device_id else dai.Device()
        pipeline = dai.Pipeline(device)
    except RuntimeError as exc:
        raise DeviceNotFoundError(f"cannot open the OAK device{f' {device_id}' if device_id else ''}: {exc}") from None
    pipeline.setAutoCalibrationMode(dai.Pipeline.AutoCalibrationMode.OFF)  # it would flash a new user calibration
    left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
    right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
    stereo = pipeline.create(dai.node.StereoDepth)
    left.requestOutput(settings.resolution, fps=settings.fps).link(stereo.left)
    right.requestOutput(settings.resolution, fps=settings.fps).link(stereo.right)
    stereo.setDefaultProfilePreset(getattr(dai.node.StereoDepth.PresetMode, settings.preset))
    stereo.setSubpixel(True)
    stereo.setSubpixelFractionalBits(settings.fractional_bits)
    stereo.setLeftRightCheck(True)
    depth_queue = stereo.depth.createOutputQueue(maxSize=4, blocking=False)
    confidence_queue = (
        stereo.confidenceMap.createOutputQueue(maxSize=4, blocking=False) if settings.confidence_map else None
    )
    imu_queue = None
    if settings.imu_rate_hz > 0 and str(device.getConnectedIMU()) not in ("", "NONE"):
        imu = pipeline.create(dai.node.IMU)
        imu.enableIMUSensor(dai.IMUSensor.GYROSCOPE_CALIBRATED, settings.imu_rate_hz)
        imu.setBatchReportThreshold(1)
        imu.setMaxBatchReports(10)
        imu_queue = imu.out.createOutputQueue(maxSize=64, blocking=False)
    return pipeline, stereo, depth_queue, confidence_queue, imu_queue


class OakSource:
    """Depth frames from a live OAK. Ends with DeviceDisconnectedError when the device goes away."""

    def __init__(self, settings: StereoSettings, *, device_id: str | None, frame_timeout_s: float) -> None:
        self.settings = settings
        self.device_id = device_id
        self.frame_timeout_s = frame_timeout_s

    def __iter__(self) -> Iterator[DepthFrame]:
        import depthai as dai

        from ingest.depthai_io import frames_from_queues, stereo_noise_from_calibration
        from ingest.imu import imu_to_camera_rotation

        pipeline, stereo, depth_queue, confidence_queue, imu_queue = build_stereo_pipeline(
            self.settings, device_id=self.device_id
        )
        with pipeline:
            pipeline.start()
            device = pipeline.getDefaultDevice()
            config = stereo.initialConfig
            calibration = device.readCalibration()
            noise = stereo_noise_from_calibration(
                calibration,
                subpixel=config.getSubpixel(),
                fractional_bits=config.getSubpixelFractionalBits(),
                where=f"OAK {device.getDeviceId()}",
            )
            unit_m = {dai.LengthUnit.MILLIMETER: 0.001, dai.LengthUnit.METER: 1.0, dai.LengthUnit.CENTIMETER: 0.01}[
                config.getDepthUnit()
            ]
            # depth is aligned to the rectified right camera: its small rectification turn is left out
            rotation = None if imu_queue is None else imu_to_camera_rotation(calibration, dai.CameraBoardSocket.CAM_C)
            yield from frames_from_queues(
                depth_queue,
                confidence_queue=confidence_queue,
                imu_queue=imu_queue,
                rotation_camera_imu=rotation,
                is_running=pipeline.isRunning,
                noise=noise,
                sensor_id=f"oak-{device.getDeviceId()}",
                unit_m=unit_m,
                frame_timeout_s=self.frame_timeout_s,
            )


@register_source("oak")
def open_oak(
    *,
    device_id: str | None = None,
    resolution: tuple[int, int] = (640, 400),
    fps: float = 30.0,
    preset: str = "ROBOTICS",
    fractional_bits: int = 5,
    confidence_map: bool = True,
    frame_timeout_s: float = 3.0,
) -> OakSource:
    """A live OAK camera; the device is opened when iteration starts."""
    import depthai as dai

    if not hasattr(dai.node.StereoDepth.PresetMode, preset):
        raise ValueError(f"unknown StereoDepth preset {preset!r}")
    settings = StereoSettings(
        resolution=tuple(resolution),  # type: ignore[arg-type]
        fps=fps,
        preset=preset,
        fractional_bits=fractional_bits,
        confidence_map=confidence_map,
    )
    return OakSource(settings, device_id=device_id, frame_timeout_s=frame_timeout_s)


def record_from_device(
    out: str, *, settings: StereoSettings, frames: int | None, duration_s: float | None, device_id: str | None = None
) -> int:
    """Record depth (and confidence) with DepthAI's RecordMessage on the device pipeline; returns frames seen."""
    import datetime
    import time
    from pathlib import Path

    import depthai as dai

    from ingest.recording import CALIBRATION, CONFIDENCE_STREAM, DEPTH_STREAM, MANIFEST, Manifest

    folder = Path(out)
    if folder.exists() and any(folder.iterdir()):
        raise DeviceError(f"{folder}: already exists and is not empty")
    # recordings hold depth (and confidence) only: the recording source does not read IMU streams yet
    no_imu = StereoSettings(**{**settings.__dict__, "imu_rate_hz": 0})
    pipeline, stereo, depth_queue, _, _ = build_stereo_pipeline(no_imu, device_id=device_id)
    folder.mkdir(parents=True, exist_ok=True)
    depth_recorder = pipeline.create(dai.node.RecordMessage)
    depth_recorder.setRecordFile(folder / DEPTH_STREAM)
    stereo.depth.link(depth_recorder.input)
    if settings.confidence_map:
        confidence_recorder = pipeline.create(dai.node.RecordMessage)
        confidence_recorder.setRecordFile(folder / CONFIDENCE_STREAM)
        stereo.confidenceMap.link(confidence_recorder.input)
    seen = 0
    start = time.monotonic()
    with pipeline:
        pipeline.start()
        device = pipeline.getDefaultDevice()
        device.readCalibration().eepromToJsonFile(str(folder / CALIBRATION))
        config = stereo.initialConfig
        manifest = Manifest(
            sensor_id=f"oak-{device.getDeviceId()}",
            subpixel=config.getSubpixel(),
            fractional_bits=config.getSubpixelFractionalBits(),
            provenance=f"recorded by scanfuse record from OAK {device.getDeviceId()}",
        )
        (folder / MANIFEST).write_text(manifest.to_json())
        while pipeline.isRunning():
            if depth_queue.get(datetime.timedelta(seconds=1)) is not None:
                seen += 1
            if (frames is not None and seen >= frames) or (
                duration_s is not None and time.monotonic() - start >= duration_s
            ):
                break
    return seen
