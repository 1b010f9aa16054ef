"""``POST /sessions/{id}/frames``: one depth frame pushed by the station, as a 16-bit PNG or DepthAI's ImgFrame
protobuf (decoded by ``ingest.frame_codecs``), journaled before the answer and fused in the background."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request
from numpy.typing import NDArray

from ingest import DepthFrame, IngestError, NoiseModel
from ingest.frame_codecs import MAX_SEQ, MAX_TIMESTAMP_S, decode_img_frame, decode_png_frame, sensor_noise_model
from service.api.deps import Admitted, ApiState, SessionDep, State
from service.api.errors import BODY_ERRORS, error_responses
from service.api.params import MATRIX4, parse_pose, pattern_query
from service.api.schemas import BINARY, FrameAccepted
from service.sessions import (
    JournalError,
    JournalFull,
    QuotaExceeded,
    Session,
    SessionBusy,
    SessionClosed,
    StationBusy,
)

PROTOBUF = "application/x-protobuf"
Pose = NDArray[np.float64] | None
FRAME_BODY = {"required": True, "content": {"image/png": BINARY, PROTOBUF: BINARY}}

router = APIRouter(tags=["frames"])


@dataclasses.dataclass(frozen=True)
class PngIntrinsics:
    """The query's pinhole intrinsics (pixels) and depth units of a PNG frame, any of them missing."""

    fx: float | None
    fy: float | None
    cx: float | None
    cy: float | None
    depth_scale: float


@router.post(
    "/sessions/{session_id}/frames",
    status_code=202,
    response_model=FrameAccepted,
    openapi_extra={"requestBody": FRAME_BODY},
    responses=error_responses(401, 403, 404, 409, 415, 429, 500, 507, *BODY_ERRORS),
)
async def push_frame(
    request: Request,
    session: SessionDep,
    state: State,
    _admitted: Admitted,
    fx: Annotated[float | None, Query(gt=0, description="PNG frames: focal length x, pixels")] = None,
    fy: Annotated[float | None, Query(gt=0, description="PNG frames: focal length y, pixels")] = None,
    cx: Annotated[float | None, Query(ge=0, description="PNG frames: principal point x, pixels")] = None,
    cy: Annotated[float | None, Query(ge=0, description="PNG frames: principal point y, pixels")] = None,
    depth_scale: Annotated[float, Query(gt=0, description="depth units per metre (1000 for mm)")] = 1000.0,
    pose: Annotated[
        str | None, pattern_query(MATRIX4, "16 comma-separated numbers, row-major camera-to-world (rigid)")
    ] = None,
    timestamp: Annotated[
        float | None,
        Query(
            ge=0,
            le=MAX_TIMESTAMP_S,
            allow_inf_nan=False,
            description="seconds (ImgFrame: its own timestamp; PNG without one: the server's receive time, Unix "
            "seconds, increasing within the session)",
        ),
    ] = None,
    seq: Annotated[int | None, Query(ge=0, le=MAX_SEQ, description="sequence number (ImgFrame: its own)")] = None,
    sensor: Literal["stereo", "structured_light", "laser"] = "structured_light",
    baseline_m: Annotated[float, Query(gt=0)] = 0.075,
    sigma_disparity_px: Annotated[float, Query(gt=0)] = 0.1,
    sigma_m: Annotated[float, Query(gt=0, description="laser: sigma along and across the ray")] = 0.0005,
) -> FrameAccepted:
    """One depth frame, in either form:

    - ``Content-Type: image/png``: a 16-bit single-channel PNG with ``fx fy cx cy`` (pixels) and
      ``depth_scale`` (units per metre);
    - ``Content-Type: application/x-protobuf``: DepthAI's serialized ``dai.proto.img_frame.ImgFrame``
      (RAW16, as in DepthAI's MCAP recordings), carrying its own intrinsics, timestamp and sequence number.

    Both take an optional ``pose`` and the sensor's noise parameters. Answered 202 once the frame is written
    to the session's recording on disk (fsync), before fusion. 429 (with Retry-After) while the session's queue
    or the station's frames waiting for fusion are full; 403 once the session's cloud or the station's disk
    share is full (the answer names the setting)."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip()
    body = await request.body()
    params = FrameParams(
        content_type=content_type,
        png=PngIntrinsics(fx, fy, cx, cy, depth_scale),
        pose=parse_pose(pose),
        timestamp=timestamp,
        seq=seq,
        noise=sensor_noise_model(sensor, baseline_m=baseline_m, sigma_disparity_px=sigma_disparity_px, sigma_m=sigma_m),
        sensor=sensor,
    )
    try:
        frame, stride = await accept_frame(state, session, body, params)
    except PushRefused as exc:
        raise HTTPException(exc.status, exc.detail, headers=exc.headers) from None
    return FrameAccepted(accepted=True, seq=frame.seq, queue_depth=session.queue_depth, stride=stride)


@dataclasses.dataclass(frozen=True)
class FrameParams:
    """What comes with a pushed frame's bytes (the POST's query, a stream message's header)."""

    content_type: str
    png: PngIntrinsics
    pose: Pose
    timestamp: float | None
    seq: int | None
    noise: NoiseModel
    sensor: str


class PushRefused(Exception):
    """A pushed frame not accepted: the HTTP status, its detail and headers (Retry-After for 429)."""

    def __init__(
        self, status: int, detail: str, headers: dict[str, str] | None = None, *, retry_after_s: float | None = None
    ) -> None:
        super().__init__(detail)
        self.status, self.detail, self.headers = status, detail, headers
        self.retry_after_s = retry_after_s  # the stream's Retry-After, finer than the header's (None: no retry)


async def accept_frame(state: ApiState, session: Session, body: bytes, params: FrameParams) -> tuple[DepthFrame, int]:
    """Decode a pushed frame and journal it durably into ``session`` (off the event loop): (the frame, the pixel
    stride it will be fused at); PushRefused says why not (nothing of it is then stored)."""
    frame = await decode_frame(state, session, body, stamped(state, session, params))
    try:
        stride = await state.in_frame_pool(lambda: session.push(frame))  # journal + fsync: off the event loop
    except Exception as exc:
        raise push_refusal(exc) from None
    return frame, stride


def stamped(state: ApiState, session: Session, params: FrameParams, *, ahead: int = 0) -> FrameParams:
    """A PNG frame's params with its sequence number and timestamp when the station sent none: the session's
    next frame number (``ahead``: frames before it not yet pushed) and the time it was received."""
    if params.content_type == PROTOBUF:  # an ImgFrame has its own
        return params
    seq = session.frames_received + ahead if params.seq is None else params.seq
    stamp = state.clock.stamp(session.id) if params.timestamp is None else params.timestamp
    return dataclasses.replace(params, seq=seq, timestamp=stamp)


async def decode_frame(state: ApiState, session: Session, body: bytes, params: FrameParams) -> DepthFrame:
    """A pushed frame's depth frame (decoded off the event loop), or PushRefused (413, 415, 422) naming the
    problem. Shared by the POST route and the stream (``WS /sessions/{id}/ingest``)."""
    if params.content_type not in ("image/png", PROTOBUF):
        raise PushRefused(415, f"frames must be sent as image/png or {PROTOBUF}, not {params.content_type!r}")
    limit = state.settings.server.max_frame_bytes
    if len(body) > limit:
        raise PushRefused(413, f"frame of {len(body)} bytes exceeds {limit}")
    sensor_id = f"{session.station}-{params.sensor}"
    seq, stamp = params.seq, params.timestamp
    try:
        if params.content_type == PROTOBUF:
            return await _decode_img_frame(
                state, body, sensor_id, params.noise, params.png.depth_scale, params.pose, stamp, seq
            )
        if seq is None or stamp is None:
            raise RuntimeError("a PNG frame's params are stamped (seq, timestamp) before it is decoded")
        return await _decode_png(state, body, sensor_id, params.noise, params.png, params.pose, stamp, seq)
    except (IngestError, ValueError) as exc:
        raise PushRefused(422, str(exc)) from None


def push_refusal(exc: Exception) -> PushRefused:
    """What a frame the session did not take (``Session.push``'s exceptions) is answered with; anything else is
    raised again (a server error)."""
    if isinstance(exc, (IngestError, ValueError)):
        return PushRefused(422, str(exc))
    if isinstance(exc, SessionBusy):  # a place frees once the frame being fused is done
        return PushRefused(429, str(exc), headers={"Retry-After": "1"}, retry_after_s=exc.retry_after_s)
    if isinstance(exc, StationBusy):
        return PushRefused(429, str(exc), headers={"Retry-After": "1"}, retry_after_s=1.0)
    if isinstance(exc, QuotaExceeded):  # only the station can free it: retrying the same frame cannot help
        return PushRefused(403, str(exc))
    if isinstance(exc, SessionClosed):
        return PushRefused(409, str(exc))
    if isinstance(exc, JournalFull):  # the data disk is full: nothing stored, send it again later
        return PushRefused(507, str(exc))
    if isinstance(exc, JournalError):
        return PushRefused(500, str(exc))
    raise exc


async def _decode_img_frame(
    state: ApiState,
    body: bytes,
    sensor_id: str,
    noise: NoiseModel,
    depth_scale: float,
    pose: Pose,
    timestamp: float | None,
    seq: int | None,
) -> DepthFrame:
    """An ImgFrame's depth frame; ``seq`` and ``timestamp``, when given, replace the frame's own."""
    frame = await state.in_frame_pool(
        lambda: decode_img_frame(body, noise=noise, sensor_id=sensor_id, unit_m=1.0 / depth_scale, pose=pose)
    )
    if seq is not None or timestamp is not None:
        frame = dataclasses.replace(
            frame,
            seq=frame.seq if seq is None else seq,
            timestamp=frame.timestamp if timestamp is None else timestamp,
        )
    return frame


async def _decode_png(
    state: ApiState,
    body: bytes,
    sensor_id: str,
    noise: NoiseModel,
    png: PngIntrinsics,
    pose: Pose,
    timestamp: float,
    seq: int,
) -> DepthFrame:
    """A 16-bit PNG's depth frame with the query's intrinsics; 422 when any of fx, fy, cx, cy is missing."""
    if png.fx is None or png.fy is None or png.cx is None or png.cy is None:
        raise ValueError("PNG frames need the intrinsics fx, fy, cx and cy (pixels)")
    intrinsics = {"fx": png.fx, "fy": png.fy, "cx": png.cx, "cy": png.cy, "depth_scale": png.depth_scale}
    return await state.in_frame_pool(
        lambda: decode_png_frame(
            body, **intrinsics, pose=pose, timestamp=timestamp, seq=seq, sensor_id=sensor_id, noise=noise
        )
    )
