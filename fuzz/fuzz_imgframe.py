"""Fuzz the DepthAI ImgFrame protobuf decoder behind POST /sessions/{id}/frames (application/x-protobuf):
``ingest.frame_codecs.decode_img_frame`` (protobuf parse, then ``ingest.recording.depth_frame_from_message``)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fuzz._harness import main, sample_frames


def one_input(data: bytes) -> None:
    import numpy as np

    from ingest import IngestError, StructuredLightNoise
    from ingest.frame_codecs import decode_img_frame

    try:
        decode_img_frame(data, noise=StructuredLightNoise(), sensor_id="fuzz", unit_m=0.001, pose=np.eye(4))
    except (IngestError, ValueError):
        pass


def seeds() -> list[bytes]:
    """Real frames as the journal (and a station) serializes them, and one message from the shipped MCAP."""
    from mcap.reader import make_reader

    from ingest.frame_codecs import encode_img_frame
    from ingest.recording import DEPTH_STREAM
    from ingest.sample_data import DEFAULT_RECORDING, sample_path

    out = [encode_img_frame(frame) for frame in sample_frames(2)]
    with open(sample_path(DEFAULT_RECORDING) / DEPTH_STREAM, "rb") as stream:
        for _schema, _channel, message in make_reader(stream).iter_messages():
            out.append(bytes(message.data))  # a full 640x480 frame, as DepthAI's RecordMessage wrote it
            break
    return out


if __name__ == "__main__":
    main("imgframe", one_input, seeds, instrument=["ingest.frame_codecs", "ingest.recording", "ingest.frames"])
