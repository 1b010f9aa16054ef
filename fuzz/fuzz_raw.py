"""Fuzz the raw depth decoder: the RAW16 pixel buffer of an ImgFrame (width, height, stride, pixel type and
bytes, ``ingest.recording._pixels``) through ``depth_frame_from_message`` to a DepthFrame in metres."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._harness import main, sample_frames

HEADER = 14  # bytes the harness reads before the pixels: width, height, stride (3 x 4), type, unit


def _message(data: bytes) -> Any:
    """An ImgFrame with the fuzzed geometry and pixel bytes, and intrinsics that fit the declared size."""
    from ingest.frame_codecs import img_frame_message_class

    message = img_frame_message_class()()
    width, height, stride = (int.from_bytes(data[i : i + 4], "little", signed=True) for i in (0, 4, 8))
    message.fb.type = data[12] if len(data) > 12 else 0
    message.fb.width, message.fb.height, message.fb.stride = width, height, stride
    message.data = data[HEADER:]
    t = message.transformation
    for row in ((10.0, 0.0, width / 2), (0.0, 10.0, height / 2), (0.0, 0.0, 1.0)):
        t.sourceIntrinsicMatrix.arrays.add().values.extend(row)
    t.width, t.height = width, height
    return message


def one_input(data: bytes) -> None:
    from ingest import IngestError, StructuredLightNoise
    from ingest.recording import depth_frame_from_message

    try:
        message = _message(data)
    except ValueError:  # protobuf refuses values outside int32 and unknown enum numbers are kept
        return
    unit = (data[13] if len(data) > 13 else 1) / 1000 or 0.001
    try:
        depth_frame_from_message(message, noise=StructuredLightNoise(), sensor_id="fuzz", unit_m=unit, where="fuzz")
    except (IngestError, ValueError):
        pass


def seeds() -> list[bytes]:
    """Real frames' RAW16 pixels with their geometry, packed and with a padded stride."""
    import numpy as np

    from ingest.frame_codecs import img_frame_message_class
    from ingest.images import metres_to_depth_units

    raw16 = img_frame_message_class()().fb.DESCRIPTOR.fields_by_name["type"].enum_type.values_by_name["RAW16"].number
    out = []
    for frame in sample_frames(2):
        raw = metres_to_depth_units(frame.depth, metres_per_unit=0.001)
        height, width = raw.shape
        for stride in (2 * width, 2 * width + 6):
            rows = np.zeros((height, stride), np.uint8)
            rows[:, : 2 * width] = raw.view(np.uint8).reshape(height, 2 * width)
            head = b"".join(v.to_bytes(4, "little") for v in (width, height, stride)) + bytes([raw16, 1])
            out.append(head + rows.tobytes())
    return out


if __name__ == "__main__":
    main("raw", one_input, seeds, instrument=["ingest.recording", "ingest.images", "ingest.frames"])
