"""The scanning-station HTTP API (FastAPI). Thin routes over ``service.sessions``; OpenAPI at /docs.

Stations authenticate with bearer tokens (``SCANFUSE_TOKENS="station=token,..."``); a session belongs to
the station that created it and is invisible (404) to the others. With no tokens configured every caller
is the station ``local`` (``scanfuse serve`` then refuses to bind beyond loopback).

``GET /metrics``: Prometheus text format of the caller's sessions (a token is needed as on every route but
/health: session ids are private to their station). ``WS /sessions/{id}/live``: frame, statistics and region
updates of a session as JSON messages; the token goes in the ``Authorization`` header or, for browsers, in a
``token`` query parameter (see ``service.live`` for the messages and close codes).

Long computations on a session's cloud (``POST /sessions/{id}/resample``, ``/compare``, ``/reconstruct``) are
background jobs: 202 with the job's status, then ``GET /jobs/{id}`` (progress) and ``GET /jobs/{id}/result``.

``GET /`` (and ``/view/{id}`` for one session): the operator's live page (``service/web``): the fused cloud
coloured by confidence, the low-confidence regions with their next views, a movable map slice, live counters.
It is static and needs no token itself; it asks for one when the API answers 401.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
import secrets
import threading
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Query, Request, Response, WebSocket
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from fusion import cloud_maps, cloud_maps_on_plane
from ingest import IngestError
from ingest.frame_codecs import MAX_SEQ, MAX_TIMESTAMP_S, decode_img_frame, decode_png_frame, sensor_noise_model
from ingest.sources.synthetic import MAX_FRAMES as SYNTHETIC_MAX_FRAMES
from service.applications import compare_surface, reconstruct_points, resample_snapshot
from service.deadlines import BodyLimits
from service.jobs import Job, JobManager, JobNotFound, JobResult, JobsBusy, Progress, Work
from service.live import (
    CLOSE_BAD_REQUEST,
    CLOSE_NOT_FOUND,
    CLOSE_POLICY,
    LiveHubs,
    LiveOptions,
    LiveRequestError,
    ServerMetrics,
    close_reason,
    stream,
)
from service.outputs import region_to_dict
from service.sessions import (
    JournalError,
    JournalFull,
    Session,
    SessionBusy,
    SessionClosed,
    SessionManager,
    SessionNotFound,
)
from service.settings import Settings, points_options, station_tokens
from service.web.vendor import THREE_VERSION, is_vendored

LOCAL_STATION = "local"
PROTOBUF = "application/x-protobuf"
WEB_STATIC = Path(__file__).with_name("web") / "static"
logger = logging.getLogger("scanfuse.app")


class SourceSpec(BaseModel):
    kind: Literal["push", "recording", "dataset", "synthetic", "oak"] = "push"
    path: str | None = Field(None, description="recording or dataset folder (kinds recording, dataset)")
    device_id: str | None = Field(None, description="oak: device id or IP (default: the first one found)")
    scene: str | None = Field(None, description="synthetic scene: plane, sphere, box, hole")
    frames: int | None = Field(None, ge=1, le=SYNTHETIC_MAX_FRAMES, description="synthetic: number of frames")
    loop: bool = Field(False, description="recording: start again at the end")
    max_frames: int | None = Field(None, ge=1, description="stop after this many frames")


class SessionCreate(BaseModel):
    source: SourceSpec = SourceSpec()
    voxel_size_m: float | None = Field(None, gt=0, le=1, description="cell size of the fused cloud")
    fidelity: bool | None = Field(None, description="fidelity weights (Sec. 6.2)")


class SessionCreated(BaseModel):
    id: str


class QueryPoints(BaseModel):
    points: list[tuple[float, float, float]] = Field(..., max_length=100_000)


class ResampleRequest(BaseModel):
    target: int | None = Field(None, ge=1, le=20_000_000, description="points to end with (below or above now)")
    max_variation: float | None = Field(
        None, gt=0, le=1 / 3, description="error bound on lambda_i: remove while none rises above it (up: insert)"
    )
    up: bool = Field(False, description="with max_variation alone: insert points instead of removing them")
    scale: float = Field(1.5, gt=0, le=10, description="global scale of Eq. 11")


# a vertex index: within the largest vertex list (an unbounded int overflowed int64: a 500)
FaceIndex = Annotated[int, Field(ge=0, lt=1_000_000)]


class CompareRequest(BaseModel):
    vertices: list[tuple[float, float, float]] = Field(
        ..., min_length=1, max_length=1_000_000, description="mesh vertices, or surface samples with weights"
    )
    faces: list[tuple[FaceIndex, FaceIndex, FaceIndex]] | None = Field(
        None, max_length=2_000_000, description="triangles"
    )
    weights: list[float] | None = Field(None, max_length=1_000_000, description="samples' areas (no faces)")


class ReconstructRequest(BaseModel):
    resolution: int = Field(128, ge=8, le=512, description="grid cells along the cloud's longest side")
    scale: float = Field(1.5, gt=0, le=10, description="kernel width in voxels (Eq. 11)")
    iterations: int = Field(300, ge=1, le=5000, description="at most this many level-set steps")


def current_station(request: Request) -> str:
    """The station a request's bearer token belongs to; 401 without a known token."""
    tokens: dict[str, str] = request.app.state.tokens
    if not tokens:
        return LOCAL_STATION
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise HTTPException(401, "missing bearer token", headers={"WWW-Authenticate": "Bearer"})
    name = token_station(tokens, token)
    if name is None:
        raise HTTPException(401, "unknown token", headers={"WWW-Authenticate": "Bearer"})
    return name


def token_station(tokens: dict[str, str], token: str) -> str | None:
    """The station of ``token`` (compared in constant time), or None."""
    for known, name in tokens.items():
        if secrets.compare_digest(known, token):
            return name
    return None


def websocket_station(websocket: WebSocket) -> str | None:
    """The station of a WebSocket's bearer header or ``token`` query parameter; None without a known one."""
    tokens: dict[str, str] = websocket.app.state.tokens
    if not tokens:
        return LOCAL_STATION
    scheme, _, token = websocket.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not token:
        token = websocket.query_params.get("token", "")
    return token_station(tokens, token) if token else None


Station = Annotated[str, Depends(current_station)]


def session_of(session_id: str, request: Request, who: Station) -> Session:
    """The caller's session ``session_id``; 404 when it does not exist or belongs to another station."""
    try:
        session: Session = request.app.state.manager.get(session_id, station=who)
    except SessionNotFound:
        raise HTTPException(404, f"no session {session_id!r}") from None
    return session


SessionDep = Annotated[Session, Depends(session_of)]


class FrameAdmission:
    """Sheds load before any work: a frame is refused (429) while its session already has ``limit`` frames
    queued or being received, so an overloaded server answers at once instead of reading, decoding and
    journaling frames it would refuse anyway (which made every station wait seconds for its answer)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._lock = threading.Lock()
        self._receiving: dict[str, int] = {}

    def __call__(self, session: SessionDep) -> Iterator[None]:
        with self._lock:
            busy = self._receiving.get(session.id, 0) + session.queue_depth
            if busy >= self.limit:
                raise HTTPException(
                    429,
                    f"session {session.id} has {busy} frames waiting or arriving (at most {self.limit}); retry later",
                    headers={"Retry-After": "1"},
                )
            self._receiving[session.id] = self._receiving.get(session.id, 0) + 1
        try:
            yield
        finally:
            with self._lock:
                left = self._receiving[session.id] - 1
                if left:
                    self._receiving[session.id] = left
                else:
                    del self._receiving[session.id]


def create_app(settings: Settings | None = None) -> FastAPI:
    """The application with its own session manager; ``settings`` default to the environment."""
    settings = settings or Settings()
    tokens = station_tokens(settings)
    manager = SessionManager(
        queue_size=settings.server.queue_size,
        region_options=settings.regions.model_dump(),
        points_options=points_options(settings),
        data_dir=settings.data_dir,
    )
    hubs = LiveHubs(coverage_threshold=settings.regions.confidence_threshold)
    metrics = ServerMetrics(manager, hubs)
    jobs = JobManager(
        folder=settings.data_dir,
        workers=settings.server.job_workers,
        max_pending=settings.server.jobs_pending,
        keep=settings.server.jobs_kept,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        for restored in manager.restore():  # every saved session, to the state of its last acknowledged frame
            metrics.watch(restored)
        if settings.server.default_session:
            source: dict[str, Any] = {"kind": "oak"}  # a live camera, reopened when it comes back
            if settings.server.source == "recording":
                source = {"kind": "recording", "path": str(settings.server.default_recording()), "loop": True}
            demo = manager.create(
                station=LOCAL_STATION if not tokens else next(iter(tokens.values())),
                source=source,
                voxel_size=settings.fusion.voxel_size_m,
                fidelity=settings.fusion.fidelity,
                persist=False,  # a demo: it starts afresh with the server
            )
            metrics.watch(demo)
        yield
        jobs.close()
        hubs.close()
        manager.close()

    app = FastAPI(title="scanfuse", version="0.1.0", lifespan=lifespan, description=__doc__)
    app.state.tokens = tokens
    app.state.manager = manager
    app.state.live = hubs
    app.state.metrics = metrics
    admission = FrameAdmission(settings.server.queue_size)

    # Content-Length over the limit: 413 without keeping the body; a chunked body is counted as it arrives (413);
    # a body trickled byte by byte gets 408 after body_timeout_s (slowloris). See service.deadlines.
    app.add_middleware(BodyLimits, seconds=settings.server.body_timeout_s, max_bytes=settings.server.max_frame_bytes)
    source_roots = _source_roots(settings)
    app.openapi = lambda: _openapi_with_links(app)  # type: ignore[method-assign]

    if not is_vendored():
        logger.warning(
            "the live page's JavaScript (three.js %s) is not vendored: / answers 503 until `make setup` or "
            "`python -m service.web.vendor` is run",
            THREE_VERSION,
        )
    app.mount("/static", StaticFiles(directory=WEB_STATIC), name="static")

    @app.get("/", include_in_schema=False)
    def live_page() -> HTMLResponse:
        """The operator's live page; it picks a session (the first running one by default)."""
        return _page()

    @app.get("/view/{session_id}", include_in_schema=False)
    def live_page_of(session_id: str) -> HTMLResponse:
        """The live page opened on one session (the page checks that it exists)."""
        return _page()

    @app.get("/sources")
    def list_sources(who: Station) -> list[dict[str, Any]]:
        """Sources a session can be started from without sending frames: the shipped recording (replayed once),
        an OAK camera, synthetic scenes. Each is a ``source`` body for ``POST /sessions``."""
        recording = str(settings.server.default_recording())
        return [
            {"label": "shipped recording (replay)", "source": {"kind": "recording", "path": recording}},
            {"label": "OAK camera", "source": {"kind": "oak"}},
            {"label": "synthetic sphere", "source": {"kind": "synthetic", "scene": "sphere", "frames": 60}},
            {"label": "synthetic box", "source": {"kind": "synthetic", "scene": "box", "frames": 60}},
            {"label": "frames pushed by the station", "source": {"kind": "push"}},
        ]

    @app.get("/health")
    def health() -> dict[str, str]:
        """Liveness: always answers, without a token."""
        return {"status": "ok"}

    @app.get("/metrics", response_class=Response)
    def read_metrics(who: Station) -> Response:
        """Prometheus text format: frames received, integrated and rejected, queue depth and live clients per
        session, sessions by state, and a histogram of push-to-fused latency, for the caller's sessions."""
        return Response(metrics.exposition(who), media_type=CONTENT_TYPE_LATEST)

    @app.post(
        "/sessions",
        status_code=201,
        response_model=SessionCreated,
        responses={403: {"description": "a recording or dataset path outside the allowed source folders"}},
    )
    def create_session(body: SessionCreate, who: Station) -> SessionCreated:
        """Start a session: frames pushed by the station, or a recording, dataset or synthetic source."""
        source = body.source.model_dump(exclude_none=True)
        if body.source.kind in ("recording", "dataset"):
            if not body.source.path:
                raise HTTPException(422, f"a {body.source.kind} source needs a path")
            source["path"] = str(_allowed_source_path(body.source.path, source_roots))
        try:
            session = manager.create(
                station=who,
                source=source,
                voxel_size=body.voxel_size_m or settings.fusion.voxel_size_m,
                fidelity=settings.fusion.fidelity if body.fidelity is None else body.fidelity,
            )
        except (IngestError, ValueError) as exc:
            raise HTTPException(422, str(exc)) from None
        metrics.watch(session)
        return SessionCreated(id=session.id)

    @app.get("/sessions")
    def list_sessions(who: Station) -> list[dict[str, Any]]:
        """The caller's sessions with their status."""
        return [s.status() for s in manager.list(station=who)]

    @app.get("/sessions/{session_id}")
    def read_session(session: SessionDep) -> dict[str, Any]:
        """State, frames integrated and rejected, points, cells, mean confidence, queue depth."""
        return session.status()

    @app.post("/sessions/{session_id}/stop")
    def stop_session(session: SessionDep) -> dict[str, Any]:
        """Stop taking frames; what was queued is still fused."""
        return manager.stop(session.id, station=session.station).status()

    @app.delete("/sessions/{session_id}", status_code=204)
    def delete_session(session_id: str, who: Station) -> Response:
        """Stop and forget a session."""
        try:
            manager.delete(session_id, station=who)
        except SessionNotFound:
            raise HTTPException(404, f"no session {session_id!r}") from None
        return Response(status_code=204)

    @app.post("/sessions/{session_id}/frames", status_code=202, openapi_extra={"requestBody": _FRAME_BODY})
    async def push_frame(
        request: Request,
        session: SessionDep,
        _admitted: None = Depends(admission),  # a local object: a string annotation (Annotated) cannot name it
        fx: Annotated[float | None, Query(gt=0, description="PNG frames: focal length x, pixels")] = None,
        fy: Annotated[float | None, Query(gt=0, description="PNG frames: focal length y, pixels")] = None,
        cx: Annotated[float | None, Query(ge=0, description="PNG frames: principal point x, pixels")] = None,
        cy: Annotated[float | None, Query(ge=0, description="PNG frames: principal point y, pixels")] = None,
        depth_scale: Annotated[float, Query(gt=0, description="depth units per metre (1000 for mm)")] = 1000.0,
        pose: Annotated[str | None, Query(description="16 comma-separated numbers, row-major camera-to-world")] = None,
        timestamp: Annotated[
            float | None,
            Query(ge=0, le=MAX_TIMESTAMP_S, allow_inf_nan=False, description="seconds (ImgFrame: its own timestamp)"),
        ] = None,
        seq: Annotated[int | None, Query(ge=0, le=MAX_SEQ, description="sequence number (ImgFrame: its own)")] = None,
        sensor: Literal["stereo", "structured_light", "laser"] = "structured_light",
        baseline_m: Annotated[float, Query(gt=0)] = 0.075,
        sigma_disparity_px: Annotated[float, Query(gt=0)] = 0.1,
        sigma_m: Annotated[float, Query(gt=0, description="laser: sigma along and across the ray")] = 0.0005,
    ) -> dict[str, Any]:
        """One depth frame, in either form:

        - ``Content-Type: image/png``: a 16-bit single-channel PNG with ``fx fy cx cy`` (pixels) and
          ``depth_scale`` (units per metre);
        - ``Content-Type: application/x-protobuf``: DepthAI's serialized ``dai.proto.img_frame.ImgFrame``
          (RAW16, as in DepthAI's MCAP recordings), carrying its own intrinsics, timestamp and sequence number.

        Both take an optional ``pose`` and the sensor's noise parameters. Answered 202 once the frame is written
        to the session's recording on disk (fsync), before fusion."""
        content_type = request.headers.get("content-type", "").split(";")[0].strip()
        if content_type not in ("image/png", PROTOBUF):
            raise HTTPException(415, f"frames must be sent as image/png or {PROTOBUF}, not {content_type!r}")
        body = await request.body()
        if len(body) > settings.server.max_frame_bytes:
            raise HTTPException(413, f"frame of {len(body)} bytes exceeds {settings.server.max_frame_bytes}")
        pose_matrix = _parse_pose(pose)
        noise = sensor_noise_model(
            sensor, baseline_m=baseline_m, sigma_disparity_px=sigma_disparity_px, sigma_m=sigma_m
        )
        sensor_id = f"{session.station}-{sensor}"
        try:
            if content_type == PROTOBUF:
                frame = await run_in_threadpool(
                    decode_img_frame,
                    body,
                    noise=noise,
                    sensor_id=sensor_id,
                    unit_m=1.0 / depth_scale,
                    pose=pose_matrix,
                )
                if seq is not None or timestamp is not None:
                    frame = dataclasses.replace(
                        frame,
                        seq=frame.seq if seq is None else seq,
                        timestamp=frame.timestamp if timestamp is None else timestamp,
                    )
            else:
                if fx is None or fy is None or cx is None or cy is None:
                    raise HTTPException(422, "PNG frames need the intrinsics fx, fy, cx and cy (pixels)")
                frame = await run_in_threadpool(
                    decode_png_frame,
                    body,
                    fx=fx,
                    fy=fy,
                    cx=cx,
                    cy=cy,
                    depth_scale=depth_scale,
                    pose=pose_matrix,
                    timestamp=0.0 if timestamp is None else timestamp,
                    seq=session.frames_received if seq is None else seq,
                    sensor_id=sensor_id,
                    noise=noise,
                )
            await run_in_threadpool(session.push, frame)  # journal + fsync: off the event loop
        except (IngestError, ValueError) as exc:
            raise HTTPException(422, str(exc)) from None
        except SessionBusy as exc:
            raise HTTPException(429, str(exc), headers={"Retry-After": "1"}) from None
        except SessionClosed as exc:
            raise HTTPException(409, str(exc)) from None
        except JournalFull as exc:  # the data disk is full: nothing stored, send it again later
            raise HTTPException(507, str(exc)) from None
        except JournalError as exc:
            raise HTTPException(500, str(exc)) from None
        return {"accepted": True, "seq": frame.seq, "queue_depth": session.queue_depth}

    @app.get("/sessions/{session_id}/cloud")
    def read_cloud(
        session: SessionDep,
        format: Literal["json", "ply", "bin"] = "json",
        max_points: Annotated[int, Query(ge=1, le=5_000_000)] = 200_000,
    ) -> Response:
        """The fused cloud: positions, normals, confidence, count (every n-th cell beyond max_points).

        ``format=bin`` (what the live page draws): little-endian float32 rows ``x, y, z, confidence`` (16 bytes a
        cell), with the headers ``X-Cells`` (cells in the cloud), ``X-Step`` (every n-th was kept) and
        ``X-Voxel-Size`` (metres)."""
        snapshot = session.snapshot()
        step = max(1, math.ceil(len(snapshot) / max_points))
        if format == "bin":
            rows = np.empty((len(snapshot.positions[::step]), 4), dtype="<f4")
            rows[:, :3] = snapshot.positions[::step]
            rows[:, 3] = snapshot.confidence[::step]
            headers = {"X-Cells": str(len(snapshot)), "X-Step": str(step), "X-Voxel-Size": f"{snapshot.voxel_size:g}"}
            return Response(rows.tobytes(), media_type="application/octet-stream", headers=headers)
        if format == "ply":
            from ingest.ply import write_cloud_ply

            buffer = io.BytesIO()
            index = np.arange(0, len(snapshot), step)
            _write_ply_buffer(buffer, snapshot, index, write_cloud_ply)
            return Response(buffer.getvalue(), media_type="application/octet-stream")
        return JSONResponse(
            {
                "cells": len(snapshot),
                "step": step,
                "positions": np.round(snapshot.positions[::step], 5).tolist(),
                "normals": np.round(snapshot.normals[::step].astype(np.float64), 4).tolist(),
                "confidence": np.round(snapshot.confidence[::step].astype(np.float64), 4).tolist(),
                "count": snapshot.count[::step].tolist(),
            }
        )

    @app.get("/sessions/{session_id}/regions")
    def read_regions(session: SessionDep, limit: Annotated[int, Query(ge=1, le=10_000)] = 50) -> list[dict[str, Any]]:
        """The low-confidence regions, best first, each with a suggested camera position and target."""
        return [region_to_dict(r) for r in session.regions()[:limit]]

    @app.get("/sessions/{session_id}/maps/{kind}")
    def read_map_slice(
        session: SessionDep,
        kind: Literal["likelihood", "confidence"],
        origin: Annotated[str, Query(description="x,y,z of the slice centre")],
        axis: Literal["x", "y", "z"] = "z",
        normal: Annotated[str | None, Query(description="x,y,z of the slice normal (instead of axis)")] = None,
        extent: Annotated[float, Query(gt=0, le=100)] = 1.0,
        resolution: Annotated[int, Query(ge=2, le=1024)] = 128,
        format: Literal["json", "npy", "png"] = "json",
    ) -> Response:
        """A plane slice of a map, normal along ``axis`` or ``normal``; confidence map: LARGER means LESS
        confident. png: jet colours (red high, blue low), scaled to the slice's maximum. Rows run along v (top
        row +v), columns along u (see fusion.plane_points); the headers ``X-Slice-U``, ``X-Slice-V`` (x,y,z)
        and ``X-Slice-Max`` (the value drawn red) place and scale it."""
        centre = _parse_vector(origin, 3, "origin")
        direction = {"x": [1.0, 0, 0], "y": [0, 1.0, 0], "z": [0, 0, 1.0]}[axis]
        if normal is not None:
            direction = _parse_vector(normal, 3, "normal")
            if not any(direction):
                raise HTTPException(422, "normal must not be the zero vector")
        snapshot = session.snapshot()
        maps = cloud_maps_on_plane(snapshot, origin=centre, normal=direction, extent=extent, resolution=resolution)
        values = maps.likelihood if kind == "likelihood" else maps.confidence
        headers = _slice_headers(maps.points, values)
        if format == "npy":
            buffer = io.BytesIO()
            np.save(buffer, values)
            return Response(buffer.getvalue(), media_type="application/octet-stream", headers=headers)
        if format == "png":
            return Response(_png_of(values), media_type="image/png", headers=headers)
        return JSONResponse({"kind": kind, "shape": list(values.shape), "values": values.tolist()}, headers=headers)

    @app.post("/sessions/{session_id}/maps/{kind}/query")
    def query_map(session: SessionDep, kind: Literal["likelihood", "confidence"], body: QueryPoints) -> dict[str, Any]:
        """Map values at the given points."""
        points = np.asarray(body.points, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(points).all():
            raise HTTPException(422, "points must be finite")
        likelihood, confidence = cloud_maps(session.snapshot(), points)
        return {"kind": kind, "values": (likelihood if kind == "likelihood" else confidence).tolist()}

    def start_job(session: Session, kind: str, params: dict[str, Any], work: Work) -> JSONResponse:
        try:
            job = jobs.submit(station=session.station, session_id=session.id, kind=kind, params=params, work=work)
        except JobsBusy as exc:
            raise HTTPException(429, str(exc), headers={"Retry-After": "5"}) from None
        except OSError as exc:  # the data dir is full or read-only: the job could not be recorded
            raise HTTPException(503, f"cannot record the job: {exc}", headers={"Retry-After": "30"}) from None
        return JSONResponse(job.status(), status_code=202, headers={"Location": f"/jobs/{job.id}"})

    @app.post("/sessions/{session_id}/resample", status_code=202)
    def resample_session(session: SessionDep, body: ResampleRequest) -> JSONResponse:
        """Start a job re-sampling the session's fused cloud (Sec. 6.1): fewer points where the confidence is
        high or more where it is low, to ``target`` points or the ``max_variation`` bound. Result: a PLY cloud."""
        if body.target is None and body.max_variation is None:
            raise HTTPException(422, "give target (points to end with) or max_variation (an error bound)")
        snapshot = session.snapshot()  # the cloud as it is now

        def work(progress: Progress, folder: Path) -> JobResult:
            path = folder / "resampled.ply"
            summary = resample_snapshot(snapshot, path, progress=progress, **body.model_dump())
            return JobResult(summary, path, "application/octet-stream")

        return start_job(session, "resample", body.model_dump(), work)

    @app.post("/sessions/{session_id}/compare", status_code=202)
    def compare_session(session: SessionDep, body: CompareRequest) -> JSONResponse:
        """Start a job computing L(S) (Sec. 6) of a surface against the session's cloud: a triangle mesh
        (vertices + faces) or surface samples (vertices + weights, their areas). Result: JSON with the value."""
        vertices = np.asarray(body.vertices, dtype=np.float64)
        if not np.isfinite(vertices).all():
            raise HTTPException(422, "vertices must be finite")
        if (body.faces is None) == (body.weights is None):
            raise HTTPException(422, "give faces (a triangle mesh) or weights (surface samples), one of them")
        faces = None if body.faces is None else np.asarray(body.faces, dtype=np.int64).reshape(-1, 3)
        if faces is not None and (faces.size == 0 or faces.min() < 0 or faces.max() >= len(vertices)):
            raise HTTPException(
                422, f"faces must be a non-empty list of triangles indexing the {len(vertices)} vertices"
            )
        weights = None if body.weights is None else np.asarray(body.weights, dtype=np.float64)
        if weights is not None and (len(weights) != len(vertices) or not (np.isfinite(weights) & (weights >= 0)).all()):
            raise HTTPException(422, "weights must be one finite, non-negative area per vertex")
        snapshot = session.snapshot()

        def work(progress: Progress, folder: Path) -> JobResult:
            return JobResult(
                compare_surface(snapshot, vertices=vertices, faces=faces, weights=weights, progress=progress)
            )

        params = {"vertices": len(vertices), "faces": None if faces is None else len(faces)}
        return start_job(session, "compare", params, work)

    @app.post("/sessions/{session_id}/reconstruct", status_code=202)
    def reconstruct_session(session: SessionDep, body: ReconstructRequest) -> JSONResponse:
        """Start a job reconstructing a watertight mesh from the session's cloud by geodesic active contours on
        its likelihood map (Sec. 6.3). Result: a binary PLY mesh."""
        snapshot = session.snapshot()

        def work(progress: Progress, folder: Path) -> JobResult:
            path = folder / "mesh.ply"
            points = np.asarray(snapshot.positions, dtype=np.float64)
            summary = reconstruct_points(
                points, path, progress=progress, comment=f"scanfuse reconstruct of session {session.id}",
                **body.model_dump(),
            )  # fmt: skip
            return JobResult(summary, path, "application/octet-stream")

        return start_job(session, "reconstruct", body.model_dump(), work)

    def job_of(job_id: str, who: str) -> Job:
        try:
            return jobs.get(job_id, station=who)
        except JobNotFound:
            raise HTTPException(404, f"no job {job_id!r}") from None

    @app.get("/jobs")
    def list_jobs(who: Station) -> list[dict[str, Any]]:
        """The caller's jobs (queued, running, and the latest finished ones)."""
        return [j.status() for j in jobs.list(station=who)]

    @app.get("/jobs/{job_id}")
    def read_job(job_id: str, who: Station) -> dict[str, Any]:
        """A job's state (queued, running, done, failed, cancelled), progress in [0, 1], error, summary."""
        return job_of(job_id, who).status()

    @app.get("/jobs/{job_id}/result")
    def read_job_result(job_id: str, who: Station) -> Response:
        """A finished job's result (PLY file or JSON); 409 with Retry-After while it runs, 410 when it was
        cancelled or the server stopped before it ended (submit it again), 422 when its input could not be
        computed, 500 when it failed otherwise."""
        job = job_of(job_id, who)
        if job.state in ("queued", "running"):
            detail = f"job {job.id} is {job.state} ({100 * job.progress:.0f}% done)"
            raise HTTPException(409, detail, headers={"Retry-After": "1"})
        if job.state == "cancelled":
            raise HTTPException(410, f"job {job.id} was cancelled")
        if job.error_kind == "restart":
            raise HTTPException(410, f"job {job.id} failed: {job.error}")
        if job.state == "failed" or job.result is None:
            raise HTTPException(422 if job.error_kind == "input" else 500, f"job {job.id} failed: {job.error}")
        if job.result.path is None:
            return JSONResponse(job.result.summary)
        filename = f"{job.kind}-{job.id}{job.result.path.suffix}"
        return FileResponse(job.result.path, media_type=job.result.media_type, filename=filename)

    @app.delete("/jobs/{job_id}")
    def cancel_job(job_id: str, who: Station) -> dict[str, Any]:
        """Cancel a queued or running job (it stops at its next progress step), or forget a finished one."""
        try:
            return jobs.cancel(job_id, station=who).status()
        except JobNotFound:
            raise HTTPException(404, f"no job {job_id!r}") from None

    @app.websocket("/sessions/{session_id}/live")
    async def live_session(websocket: WebSocket, session_id: str) -> None:
        """Live frame, statistics and region updates of a session (messages and close codes: service.live)."""
        await websocket.accept()  # before the checks: browsers see a close code and reason, not a refusal
        who = websocket_station(websocket)
        if who is None:
            await websocket.close(CLOSE_POLICY, "missing or unknown token")
            return
        try:
            options = LiveOptions.from_query(websocket.query_params)
        except LiveRequestError as exc:
            await websocket.close(CLOSE_BAD_REQUEST, close_reason(str(exc)))
            return
        try:
            session = manager.get(session_id, station=who)
        except SessionNotFound:
            await websocket.close(CLOSE_NOT_FOUND, close_reason(f"no session {session_id!r}"))
            return
        await stream(websocket, session, hubs, options)

    return app


_FRAME_BODY = {
    "required": True,
    "content": {
        "image/png": {"schema": {"type": "string", "format": "binary"}},
        PROTOBUF: {"schema": {"type": "string", "format": "binary"}},
    },
}


def _source_roots(settings: Settings) -> list[Path]:
    """Folders under which a station may open recordings and datasets: the shipped samples, the default
    recording and ``server.source_roots``, resolved (symbolic links followed)."""
    from ingest.sample_data import sample_path

    roots = [sample_path(""), settings.server.default_recording(), *settings.server.source_roots]
    return [Path(root).resolve() for root in roots]


def _allowed_source_path(path: str, roots: list[Path]) -> Path:
    """``path`` resolved, when it lies under one of ``roots``; 403 otherwise (without saying whether it exists)."""
    if "\x00" in path:
        raise HTTPException(422, "the source path contains a NUL character")
    try:
        resolved = Path(path).resolve()
    except (OSError, RuntimeError, ValueError):
        raise HTTPException(403, f"source path {path!r} is outside the allowed source folders") from None
    if not any(resolved == root or resolved.is_relative_to(root) for root in roots):
        raise HTTPException(
            403,
            f"source path {path!r} is outside the allowed source folders (the shipped samples, the default "
            "recording and SCANFUSE_SERVER__SOURCE_ROOTS)",
        )
    return resolved


def _openapi_with_links(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI schema with links from POST /sessions (201) to every operation taking a ``session_id``, and
    from every 202 job answer to every operation taking a ``job_id`` (clients and stateful testers chain them)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi

    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    paths: dict[str, dict[str, Any]] = schema.get("paths", {})

    def consumers(parameter: str) -> dict[str, Any]:
        links: dict[str, Any] = {}
        for path, operations in paths.items():
            for method, operation in operations.items():
                names = {p.get("name") for p in operation.get("parameters", []) if p.get("in") == "path"}
                if parameter in names:
                    links[operation["operationId"]] = {
                        "operationId": operation["operationId"],
                        "parameters": {parameter: "$response.body#/id"},
                        "description": f"{method.upper()} {path} on the created resource",
                    }
        return links

    session_links, job_links = consumers("session_id"), consumers("job_id")
    for path, operations in paths.items():
        for method, operation in operations.items():
            responses = operation.get("responses", {})
            if path == "/sessions" and method == "post" and "201" in responses:
                responses["201"]["links"] = session_links
            elif (
                "{session_id}" in path
                and method == "post"
                and "202" in responses
                and path.endswith(("/resample", "/compare", "/reconstruct"))
            ):
                responses["202"]["links"] = job_links
    app.openapi_schema = schema
    return schema


def _page() -> HTMLResponse:
    if not is_vendored():
        return HTMLResponse(
            "<!doctype html><title>scanfuse: set-up incomplete</title><h1>scanfuse: the page cannot load</h1>"
            f"<p>Its JavaScript (three.js {THREE_VERSION}) is not vendored into the package. Run <code>make setup"
            "</code> or <code>python -m service.web.vendor</code> (it fetches the pinned npm tarball once), then "
            "reload.</p>",
            status_code=503,
        )
    return HTMLResponse((WEB_STATIC / "index.html").read_text(encoding="utf-8"))


def _png_of(values: np.ndarray) -> bytes:
    """(H, W) values as a jet-coloured PNG, first row at the top."""
    from matplotlib import colormaps
    from PIL import Image

    top = float(values.max())
    scaled = values / top if top > 0 else np.zeros_like(values)
    rgb = (colormaps["jet"](scaled)[..., :3] * 255).astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    return buffer.getvalue()


def _slice_headers(points: np.ndarray, values: np.ndarray) -> dict[str, str]:
    """X-Slice-U/V: the unit axes of an (H, W, 3) slice's columns and rows (top row +v); X-Slice-Max."""
    u = points[0, -1] - points[0, 0]
    v = points[0, 0] - points[-1, 0]
    u, v = u / (np.linalg.norm(u) or 1.0), v / (np.linalg.norm(v) or 1.0)
    return {
        "X-Slice-U": ",".join(f"{c:.6f}" for c in u),
        "X-Slice-V": ",".join(f"{c:.6f}" for c in v),
        "X-Slice-Max": f"{float(values.max()) if values.size else 0.0:.6g}",
    }


def _parse_vector(text: str, count: int, name: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise HTTPException(422, f"{name} must be {count} comma-separated numbers, got {text!r}") from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise HTTPException(422, f"{name} must be {count} comma-separated finite numbers, got {len(values)}")
    return values


def _parse_pose(text: str | None) -> np.ndarray | None:
    if text is None:
        return None
    return np.array(_parse_vector(text, 16, "pose")).reshape(4, 4)


def _write_ply_buffer(buffer: io.BytesIO, snapshot: Any, index: np.ndarray, writer: Any) -> None:
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "cloud.ply"
        writer(
            path,
            snapshot.positions[index],
            normals=snapshot.normals[index],
            confidence=snapshot.confidence[index],
            fidelity=snapshot.fidelity[index],
            count=snapshot.count[index],
            covariances=snapshot.covariances[index],
        )
        buffer.write(path.read_bytes())
