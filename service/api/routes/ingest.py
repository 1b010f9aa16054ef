"""``WS /sessions/{id}/ingest``: a station's frames over one WebSocket, each acknowledged once it is durable.

Each binary message is one frame: a 4-byte big-endian length N, N bytes of a UTF-8 JSON header, then the frame's
bytes (a 16-bit PNG or DepthAI's ImgFrame protobuf, as ``POST /sessions/{id}/frames`` takes them). The header
holds what that route's query holds (``StreamFrameHeader``): content_type ("image/png" or
"application/x-protobuf"), fx, fy, cx, cy, depth_scale, pose (16 numbers, row-major camera-to-world, or null),
timestamp, seq, sensor, baseline_m, sigma_disparity_px, sigma_m.

The server answers every frame, in the order sent, with one text message:

- ``{"type": "ack", "seq", "queue_depth", "queue_size", "stride"}`` once the frame is in the session's journal
  (fsync): the same guarantee as the POST route's 202; queue_depth: the frames now waiting for fusion, of at most
  queue_size; stride is the pixel stride it will be fused at;
- ``{"type": "refused", "seq", "status", "detail", "retry_after_s"}`` when it was not taken (nothing of it is
  stored): status is the POST route's status code for the same cause (422 a bad frame or header, 429 fusion
  behind, with retry_after_s, 403 a full quota, 409 a stopped session, 413, 415, 507, 500); seq is null when the
  header could not be read. For a full queue, retry_after_s is when a place is expected to free (what the frame
  being fused has left, 0.01-1 s), finer than the POST route's whole-second Retry-After. The connection stays
  open.

A station may send frames before the acknowledgements of earlier ones come (they wait in the connection's
buffers; the station should keep at most ``server.queue_size`` unacknowledged). The frames waiting when the server
takes the next ones (at most ``server.group_commit_frames``) are decoded side by side and journaled with one commit (one
fsync per file: group commit); their answers follow that commit, in the order sent. The token and close codes are
those of the live stream (``service.live``): 1008 without a known token, 4404 for another station's or no
session.
"""

from __future__ import annotations

import asyncio
import json
import struct
from collections.abc import Awaitable
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.types import Message

from ingest import DepthFrame
from ingest.frame_codecs import MAX_SEQ, MAX_TIMESTAMP_S, sensor_noise_model
from service.api.deps import ApiState, websocket_session
from service.api.routes.frames import FrameParams, PngIntrinsics, PushRefused, decode_frame, push_refusal, stamped
from service.sessions import Session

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
    """A push session's frames over one WebSocket (messages: this module's docstring). A reader takes the
    messages as they come; the frames waiting when the last commit ended make the next one."""
    session = await websocket_session(websocket, session_id)
    if session is None:
        return
    state: ApiState = websocket.app.state.api
    most = min(state.settings.server.queue_size, state.settings.server.group_commit_frames)
    inbox: asyncio.Queue[Message] = asyncio.Queue(maxsize=most)
    reader = asyncio.create_task(_read(websocket, inbox))
    try:
        while True:
            batch = [await inbox.get()]
            while len(batch) < most and not inbox.empty():
                batch.append(inbox.get_nowait())
            frames = [m for m in batch if m["type"] == "websocket.receive"]
            answers = await _take(state, session, frames)
            if batch[-1]["type"] == "websocket.disconnect":  # the frames before it are journaled, unanswered
                return
            for answer in answers:
                await websocket.send_text(json.dumps(answer))
    except WebSocketDisconnect:
        return
    finally:
        reader.cancel()


async def _read(websocket: WebSocket, inbox: asyncio.Queue[Message]) -> None:
    """Move the connection's messages into ``inbox`` until the station goes (a disconnect message ends it)."""
    try:
        while True:
            message = await websocket.receive()
            await inbox.put(message)
            if message["type"] == "websocket.disconnect":
                return
    except (WebSocketDisconnect, RuntimeError):  # gone without a disconnect message
        await inbox.put({"type": "websocket.disconnect"})


async def _take(state: ApiState, session: Session, messages: list[Message]) -> list[dict[str, Any]]:
    """Decode ``messages``' frames side by side, push the good ones with one journal commit, and answer each
    message (ack or refused), in order."""
    answers: list[dict[str, Any] | None] = [None] * len(messages)
    decodes: dict[int, Awaitable[DepthFrame]] = {}
    seqs: list[int | None] = [None] * len(messages)
    for i, message in enumerate(messages):
        data = message.get("bytes")
        try:
            if data is None:
                raise PushRefused(422, "frames are binary messages (4-byte header length, JSON header, frame)")
            try:
                header, body = split_message(data)
            except ValueError as exc:
                raise PushRefused(422, str(exc)) from None
            seqs[i] = header.seq
            params = stamped(state, session, frame_params(header), ahead=len(decodes))
            decodes[i] = decode_frame(state, session, body, params)
        except PushRefused as exc:
            answers[i] = _refused(seqs[i], exc)
    decoded = await asyncio.gather(*decodes.values(), return_exceptions=True)
    frames: dict[int, DepthFrame] = {}
    for i, result in zip(decodes, decoded, strict=True):
        if isinstance(result, PushRefused):
            answers[i] = _refused(seqs[i], result)
        elif isinstance(result, BaseException):
            raise result
        else:
            frames[i] = result
    if frames:
        outcomes = await state.in_frame_pool(lambda: session.push_frames(list(frames.values())))
        for (i, frame), outcome in zip(frames.items(), outcomes, strict=True):
            if isinstance(outcome, Exception):
                answers[i] = _refused(seqs[i], push_refusal(outcome))
            else:
                answers[i] = {
                    "type": "ack",
                    "seq": int(frame.seq),
                    "queue_depth": session.queue_depth,
                    "queue_size": session.queue_size,
                    "stride": outcome,
                }
    return [answer for answer in answers if answer is not None]


def _refused(seq: int | None, exc: PushRefused) -> dict[str, Any]:
    retry = exc.retry_after_s  # 429 only: when to send the frame again
    return {"type": "refused", "seq": seq, "status": exc.status, "detail": exc.detail, "retry_after_s": retry}
