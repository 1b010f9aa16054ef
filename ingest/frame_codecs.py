"""Depth frames on the wire: DepthAI's ImgFrame protobuf and 16-bit PNG with its intrinsics.

The same codecs serve the service's push route (decoding what a station sends) and the session journal
(encoding frames into DepthAI's MCAP recording format), so a frame means the same thing in both places.

- ImgFrame: DepthAI's ``dai.proto.img_frame.ImgFrame`` (RAW16 millimetres, intrinsics in its
  transformation, its own timestamp and sequence number); the schema is the installed depthai's own, as its
  RecordMessage node writes it.
- PNG: a single-channel 16-bit PNG whose intrinsics (fx, fy, cx, cy, pixels) and depth scale (units per
  metre) travel beside it.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ingest.errors import FrameError
from ingest.frames import DepthFrame
from ingest.images import decode_depth_png, depth_units_to_metres, metres_to_depth_units
from ingest.noise import LaserNoise, NoiseModel, StereoNoise, StructuredLightNoise, noise_model_from_dict
from ingest.recording import DEPTH_STREAM, IMG_FRAME_SCHEMA, Manifest, depth_frame_from_message

JOURNAL_UNIT_M = 0.001  # the journal stores RAW16 millimetres, as DepthAI's StereoDepth outputs them
SensorKind = Literal["stereo", "structured_light", "laser"]


@dataclass(frozen=True)
class ImgFrameSchema:
    data: bytes
    message_class: Any
    raw16: int


@lru_cache(maxsize=1)
def img_frame_schema() -> ImgFrameSchema:
    """DepthAI's ImgFrame protobuf schema, as its RecordMessage node writes it (one frame, host-only)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    from ingest.depthai_io import calibration_for_intrinsics
    from ingest.recording import write_recording  # recording imports nothing of this module

    K = np.array([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]])
    frame = DepthFrame(
        depth=np.ones((6, 8), np.float32), K=K, pose=None, timestamp=0.0, seq=0, sensor_id="schema",
        noise=noise_model_from_dict({"kind": "structured_light"}),
    )  # fmt: skip
    with tempfile.TemporaryDirectory() as folder:
        calibration = calibration_for_intrinsics(K=K, width=8, height=6, board="schema")
        write_recording([frame], Path(folder) / "r", calibration=calibration, manifest=Manifest())
        with open(Path(folder) / "r" / DEPTH_STREAM, "rb") as fh:
            summary = make_reader(fh).get_summary()
    if summary is None:
        raise RuntimeError("DepthAI's RecordMessage wrote an MCAP without a summary")
    schema = next(s for s in summary.schemas.values() if s.name == IMG_FRAME_SCHEMA)
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    descriptor = pool.FindMessageTypeByName(IMG_FRAME_SCHEMA)
    message_class = message_factory.GetMessageClass(descriptor)
    raw16 = descriptor.fields_by_name["fb"].message_type.fields_by_name["type"].enum_type.values_by_name["RAW16"].number
    return ImgFrameSchema(data=schema.data, message_class=message_class, raw16=raw16)


MAX_TIMESTAMP_S = 1e10  # seconds; the MCAP stores unsigned 64-bit nanoseconds


MAX_SEQ = 2**32 - 1  # the ImgFrame's sequence number is a uint32

# pinhole intrinsics a PNG frame may give, pixels: the journal stores them as DepthAI's float32 calibration,
# where 1e-300 rounds to 0 and 1e300 to infinity (and a real camera's lie far inside these bounds)
FOCAL_RANGE_PX = (1.0, 1e6)
PRINCIPAL_RANGE_PX = (0.0, 1e6)
DEPTH_SCALE_RANGE = (1e-3, 1e9)  # depth units per metre: from kilometres to nanometres


def img_frame_message_class() -> Any:
    """The protobuf class of DepthAI's ImgFrame messages (from the installed depthai's own schema)."""
    return img_frame_schema().message_class


def check_stamps(frame: DepthFrame) -> None:
    """ValueError unless the frame's timestamp is in [0, MAX_TIMESTAMP_S] s and its seq in [0, MAX_SEQ]: the MCAP
    stores times as unsigned 64-bit nanoseconds and sequence numbers as uint32, and a value outside them would
    break the journal on disk."""
    if not (math.isfinite(frame.timestamp) and 0 <= frame.timestamp <= MAX_TIMESTAMP_S):
        raise ValueError(f"the frame's timestamp {frame.timestamp!r} s is outside 0..{MAX_TIMESTAMP_S:g} s")
    if not 0 <= frame.seq <= MAX_SEQ:
        raise ValueError(f"the frame's sequence number {frame.seq} is outside 0..{MAX_SEQ}")


def encode_img_frame(frame: DepthFrame) -> bytes:
    """The frame as a DepthAI ImgFrame protobuf message (RAW16 millimetres, intrinsics in its transformation)."""
    return encode_img_frame_raw(frame)[0]


def encode_img_frame_raw(frame: DepthFrame) -> tuple[bytes, NDArray[np.uint16]]:
    """``encode_img_frame``'s message and the RAW16 depth it holds."""
    schema = img_frame_schema()
    message = schema.message_class()
    raw = metres_to_depth_units(frame.depth, metres_per_unit=JOURNAL_UNIT_M)
    height, width = raw.shape
    message.fb.type = schema.raw16
    message.fb.width, message.fb.height, message.fb.stride, message.fb.bytesPP = width, height, 2 * width, 2
    message.data = np.ascontiguousarray(raw).tobytes()
    nanoseconds = round(float(frame.timestamp) * 1e9)
    for stamp in (message.ts, message.tsDevice):
        stamp.sec, stamp.nsec = divmod(nanoseconds, 1_000_000_000)
    message.sequenceNum = int(frame.seq)
    t = message.transformation
    for target, matrix in ((t.sourceIntrinsicMatrix, frame.K), (t.transformationMatrix, np.eye(3))):
        for row in matrix:
            target.arrays.add().values.extend(float(v) for v in row)
    t.width, t.height, t.srcWidth, t.srcHeight = width, height, width, height
    return bytes(message.SerializeToString()), raw


def decode_img_frame(
    body: bytes, *, noise: NoiseModel, sensor_id: str, unit_m: float, pose: np.ndarray | None
) -> DepthFrame:
    """A DepthFrame from DepthAI's serialized ImgFrame protobuf; ValueError naming what is wrong, including
    intrinsics outside the ranges a PNG frame's must lie in (:func:`check_intrinsics`)."""
    from google.protobuf.message import DecodeError

    try:
        message = img_frame_message_class().FromString(body)
    except DecodeError as exc:
        raise ValueError(f"the frame is not a serialized dai.proto.img_frame.ImgFrame: {exc}") from None
    frame = depth_frame_from_message(
        message, noise=noise, sensor_id=sensor_id, unit_m=unit_m, pose=pose, where="the ImgFrame"
    )
    K = frame.K
    check_intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], where="the ImgFrame's intrinsics: ")
    return frame


def check_intrinsics(*, fx: float, fy: float, cx: float, cy: float, depth_scale: float = 1e3, where: str = "") -> None:
    """FrameError unless fx, fy lie in :data:`FOCAL_RANGE_PX`, cx, cy in :data:`PRINCIPAL_RANGE_PX` and depth_scale
    in :data:`DEPTH_SCALE_RANGE` (beyond them back-projection overflows or rounds to zero)."""
    for name, value, (low, high) in (
        ("fx", fx, FOCAL_RANGE_PX),
        ("fy", fy, FOCAL_RANGE_PX),
        ("cx", cx, PRINCIPAL_RANGE_PX),
        ("cy", cy, PRINCIPAL_RANGE_PX),
        ("depth_scale", depth_scale, DEPTH_SCALE_RANGE),
    ):
        if not low <= value <= high:  # NaN fails too
            raise FrameError(f"{where}{name} must lie in [{low:g}, {high:g}], got {float(value)!r}")


def decode_png_frame(
    body: bytes,
    *,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    depth_scale: float,
    pose: NDArray[np.float64] | None,
    timestamp: float,
    seq: int,
    sensor_id: str,
    noise: NoiseModel,
) -> DepthFrame:
    """A DepthFrame from a 16-bit single-channel PNG; ``depth_scale`` in depth units per metre (1000: mm).

    ``FrameError`` (a ValueError) naming what is wrong with the image or the intrinsic out of its range
    (:data:`FOCAL_RANGE_PX`, :data:`PRINCIPAL_RANGE_PX`, :data:`DEPTH_SCALE_RANGE`)."""
    check_intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, depth_scale=depth_scale)
    raw = decode_depth_png(body, name="the frame")
    return DepthFrame(
        depth=depth_units_to_metres(raw, metres_per_unit=1.0 / depth_scale),
        K=np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
        pose=pose,
        timestamp=timestamp,
        seq=seq,
        sensor_id=sensor_id,
        noise=noise,
    )


def sensor_noise_model(
    sensor: SensorKind, *, baseline_m: float = 0.075, sigma_disparity_px: float = 0.1, sigma_m: float = 0.0005
) -> NoiseModel:
    """The noise model a station names with its frames: ``stereo`` (baseline, disparity sigma), ``laser``
    (constant sigma along and across the ray) or ``structured_light`` (Nguyen et al. 2012)."""
    if sensor == "stereo":
        return StereoNoise(baseline_m=baseline_m, sigma_disparity_px=sigma_disparity_px)
    if sensor == "laser":
        return LaserNoise(sigma_axial_m=sigma_m, sigma_lateral_m=sigma_m)
    if sensor == "structured_light":
        return StructuredLightNoise()
    raise ValueError(f"unknown sensor {sensor!r}: stereo, structured_light or laser")
