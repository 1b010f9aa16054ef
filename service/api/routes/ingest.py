"""``WS /sessions/{id}/ingest``: a station's frames over one WebSocket, each acknowledged once it is durable.

Each binary message is one frame: a 4-byte big-endian length N, N bytes of a UTF-8 JSON header, then the frame's
bytes (a 16-bit PNG or DepthAI's ImgFrame protobuf, as ``POST /sessions/{id}/frames`` takes them). The header
holds what that route's query holds (``StreamFrameHeader``): content_type ("image/png" or
"application/x-protobuf"), fx, fy, cx, cy, depth_scale, pose (16 numbers, row-major camera-to-world, or null),
timestamp, seq, sensor, baseline_m, sigma_disparity_px, sigma_m.

The server answers every frame, in the order sent, with one text message:

- ``{"type": "ack", "seq", "queue_depth", "stride"}`` once the frame is in the session's journal (fsync): the
  same guarantee as the POST route's 202; stride is the pixel stride it will be fused at;
- ``{"type": "refused", "seq", "status", "detail", "retry_after_s"}`` when it was not taken (nothing of it is
  stored): status is the POST route's status code for the same cause (422 a bad frame or header, 429 fusion
  behind, with retry_after_s, 403 a full quota, 409 a stopped session, 413, 415, 507, 500); seq is null when the
  header could not be read. The connection stays open.

A station may send frames before the acknowledgements of earlier ones come (they wait in the connection's
buffers; the station should keep at most ``server.queue_size`` unacknowledged). The token and close codes are
those of the live stream (``service.live``): 1008 without a known token, 4404 for another station's or no
session.
"""

from __future__ import annotations

import json
import struct
from typing import Literal

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ingest.frame_codecs import MAX_SEQ, MAX_TIMESTAMP_S, sensor_noise_model
from service.api.deps import ApiState, websocket_session
from service.api.routes.frames import FrameParams, PngIntrinsics, PushRefused, accept_frame

router = APIRouter(tags=["frames"])
HEADER_LENGTH = struct.Struct(">I")
MAX_HEADER_BYTES = 64 * 1024


class StreamFrameHeader(BaseModel):
    """The header of one frame on ``WS /sessions/{id}/ingest`` (the POST route's query, as JSON)."""

    model_config = ConfigDict(extra="forbid")

    content_type: Literal["image/png", "application/x-protobuf"]
    fx: float | None = Field(None, gt=0)
    fy: float | None = Field(None, gt=0)
    cx: float | None = Field(None, ge=0)
    cy: float | None = Field(None, ge=0)
    depth_scale: float = Field(1000.0, gt=0)
    pose: list[float] | None = Field(None, min_length=16, max_length=16)
    timestamp: float | None = Field(None, ge=0, le=MAX_TIMESTAMP_S, allow_inf_nan=False)
    seq: int | None = Field(None, ge=0, le=MAX_SEQ)
    sensor: Literal["stereo", "structured_light", "laser"] = "structured_light"
    baseline_m: float = Field(0.075, gt=0)
    sigma_disparity_px: float = Field(0.1, gt=0)
    sigma_m: float = Field(0.0005, gt=0)


def split_message(message: bytes) -> tuple[StreamFrameHeader, bytes]:
    """(header, frame bytes) of one stream message; ValueError naming what is wrong."""
    if len(message) < HEADER_LENGTH.size:
        raise ValueError("a frame message starts with a 4-byte big-endian header length")
    (length,) = HEADER_LENGTH.unpack_from(message)
    if length > MAX_HEADER_BYTES or HEADER_LENGTH.size + length > len(message):
        raise ValueError(f"the header length {length} exceeds the message or {MAX_HEADER_BYTES} bytes")
    try:
        header = StreamFrameHeader.model_validate_json(message[HEADER_LENGTH.size : HEADER_LENGTH.size + length])
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'header'}: {e['msg']}" for e in exc.errors())
        raise ValueError(f"bad frame header: {problems}") from None
    if header.pose is not None and not np.isfinite(header.pose).all():
        raise ValueError("bad frame header: pose must be 16 finite numbers")
    return header, message[HEADER_LENGTH.size + length :]


def frame_params(header: StreamFrameHeader) -> FrameParams:
    return FrameParams(
        content_type=header.content_type,
        png=PngIntrinsics(header.fx, header.fy, header.cx, header.cy, header.depth_scale),
        pose=None if header.pose is None else np.array(header.pose, dtype=np.float64).reshape(4, 4),
        timestamp=header.timestamp,
        seq=header.seq,
        noise=sensor_noise_model(
            header.sensor,
            baseline_m=header.baseline_m,
            sigma_disparity_px=header.sigma_disparity_px,
            sigma_m=header.sigma_m,
        ),
        sensor=header.sensor,
    )


@router.websocket("/sessions/{session_id}/ingest")
async def ingest_frames(websocket: WebSocket, session_id: str) -> None:
    """A push session's frames over one WebSocket (messages: this module's docstring)."""
    session = await websocket_session(websocket, session_id)
    if session is None:
        return
    state: ApiState = websocket.app.state.api
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            seq: int | None = None
            try:
                if data is None:
                    raise PushRefused(422, "frames are binary messages (4-byte header length, JSON header, frame)")
                try:
                    header, body = split_message(data)
                except ValueError as exc:
                    raise PushRefused(422, str(exc)) from None
                seq = header.seq
                frame, stride = await accept_frame(state, session, body, frame_params(header))
            except PushRefused as exc:
                retry = 1.0 if exc.status == 429 else None
                refusal = {"type": "refused", "seq": seq, "status": exc.status, "detail": exc.detail}
                await websocket.send_text(json.dumps({**refusal, "retry_after_s": retry}))
                continue
            ack = {"type": "ack", "seq": int(frame.seq), "queue_depth": session.queue_depth, "stride": stride}
            await websocket.send_text(json.dumps(ack))
    except WebSocketDisconnect:
        return
