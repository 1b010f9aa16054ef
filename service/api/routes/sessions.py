"""Sessions: ``GET /sources``, ``POST /sessions``, ``GET /sessions``, ``GET``/``DELETE /sessions/{id}``,
``POST /sessions/{id}/stop``. A session belongs to the station that created it; others get 404."""

from __future__ import annotations

import threading
from pathlib import Path

from fastapi import APIRouter, HTTPException, Response

from ingest import IngestError
from service.api.deps import SessionDep, State, Station
from service.api.errors import BODY_ERRORS, error_responses
from service.api.schemas import (
    OakSource,
    PushSource,
    RecordingSource,
    SessionCreate,
    SessionCreated,
    SessionStatus,
    SourceOption,
    SyntheticSource,
)
from service.sessions import SessionNotFound
from service.settings import Settings

router = APIRouter(tags=["sessions"])
_creating = threading.Lock()


@router.get("/sources", response_model=list[SourceOption], responses=error_responses(401))
def list_sources(state: State, who: Station) -> list[SourceOption]:
    """Sources a session can be started from without sending frames: the shipped recording (replayed once),
    an OAK camera, synthetic scenes. Each is a ``source`` body for ``POST /sessions``."""
    recording = str(state.settings.server.default_recording())
    return [
        SourceOption(label="shipped recording (replay)", source=RecordingSource(kind="recording", path=recording)),
        SourceOption(label="OAK camera", source=OakSource(kind="oak")),
        SourceOption(label="synthetic sphere", source=SyntheticSource(kind="synthetic", scene="sphere", frames=60)),
        SourceOption(label="synthetic box", source=SyntheticSource(kind="synthetic", scene="box", frames=60)),
        SourceOption(label="frames pushed by the station", source=PushSource()),
    ]


@router.post(
    "/sessions",
    status_code=201,
    response_model=SessionCreated,
    responses=error_responses(401, 403, 429, *BODY_ERRORS),
)
def create_session(body: SessionCreate, state: State, who: Station) -> SessionCreated:
    """Start a session: frames pushed by the station, or a recording, dataset, synthetic or OAK source.
    Recording and dataset paths must lie under the allowed source folders (403 otherwise)."""
    source = body.source.model_dump(exclude_none=True)
    if isinstance(source.get("path"), str):
        source["path"] = str(allowed_source_path(source["path"], state.source_roots))
    settings = state.settings
    voxel_size = body.voxel_size_m or settings.fusion.voxel_size_m
    if voxel_size < settings.server.min_voxel_size_m:
        raise HTTPException(
            422,
            f"voxel_size_m must be at least {settings.server.min_voxel_size_m:g} m "
            f"(SCANFUSE_SERVER__MIN_VOXEL_SIZE_M), got {voxel_size:g}",
        )
    limit = settings.server.sessions_per_station
    with _creating:  # counted and created at once: concurrent requests cannot pass the limit together
        if len(state.manager.list(station=who)) >= limit:
            raise HTTPException(
                429, f"this station holds {limit} sessions (SCANFUSE_SERVER__SESSIONS_PER_STATION): delete one first"
            )
        try:
            session = state.manager.create(
                station=who,
                source=source,
                voxel_size=voxel_size,
                fidelity=settings.fusion.fidelity if body.fidelity is None else body.fidelity,
            )
        except (IngestError, ValueError) as exc:
            raise HTTPException(422, str(exc)) from None
    state.metrics.watch(session)
    return SessionCreated(id=session.id)


@router.get("/sessions", response_model=list[SessionStatus], responses=error_responses(401))
def list_sessions(state: State, who: Station) -> list[SessionStatus]:
    """The caller's sessions with their status, the statistics as of each one's last refresh (``stale_frames``)."""
    return [SessionStatus.model_validate(s.status(refresh=False)) for s in state.manager.list(station=who)]


@router.get("/sessions/{session_id}", response_model=SessionStatus, responses=error_responses(401, 404))
def read_session(session: SessionDep) -> SessionStatus:
    """State, frames integrated and rejected, points, cells, mean confidence, queue depth."""
    return SessionStatus.model_validate(session.status())


@router.post("/sessions/{session_id}/stop", response_model=SessionStatus, responses=error_responses(401, 404))
def stop_session(session: SessionDep, state: State) -> SessionStatus:
    """Stop taking frames; what was queued is still fused."""
    return SessionStatus.model_validate(state.manager.stop(session.id, station=session.station).status())


@router.delete(
    "/sessions/{session_id}",
    status_code=204,
    response_class=Response,
    responses={204: {"description": "stopped and forgotten"}, **error_responses(401, 404)},
)
def delete_session(session_id: str, state: State, who: Station) -> Response:
    """Stop and forget a session (then 404 on every route)."""
    try:
        state.manager.delete(session_id, station=who)
    except SessionNotFound:
        raise HTTPException(404, f"no session {session_id!r}") from None
    state.clock.forget(session_id)
    return Response(status_code=204)


def source_roots(settings: Settings) -> list[Path]:
    """Folders under which a station may open recordings and datasets: the shipped samples, the default
    recording and ``server.source_roots``, resolved (symbolic links followed)."""
    from ingest.sample_data import sample_path

    roots = [sample_path(""), settings.server.default_recording(), *settings.server.source_roots]
    return [Path(root).resolve() for root in roots]


def allowed_source_path(path: str, roots: list[Path]) -> Path:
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
