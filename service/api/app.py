"""The scanning-station HTTP API (FastAPI): thin routes (``service.api.routes``) over ``service.sessions``;
OpenAPI at /openapi.json, docs at /docs.

Stations authenticate with bearer tokens (``SCANFUSE_TOKENS="station=token,..."``); a session belongs to
the station that created it and is invisible (404) to the others. With no tokens configured every caller
is the station ``local``: the app then refuses a non-loopback ``server.host`` and serves only loopback peers,
loopback ``Host`` names and (WebSockets, state changes) loopback ``Origin``s (``service.api.guard``). Every
error answer is ``{"detail": "..."}``; a request that fails validation (422) also lists its fields in ``errors``.

``GET /metrics``: Prometheus text format of the caller's sessions (a token is needed as on every route but
/health: session ids are private to their station). ``WS /sessions/{id}/live``: frame, statistics and region
updates of a session as JSON messages; the token goes in the ``Authorization`` header or, for browsers, in a
subprotocol (``service.api.deps.websocket_station``; a ``token`` query parameter is still accepted); see
``service.live`` for the messages and close codes.

Long computations on a session's cloud (``POST /sessions/{id}/resample``, ``/compare``, ``/reconstruct``) are
background jobs: 202 with the job's status, then ``GET /jobs/{id}`` (progress) and ``GET /jobs/{id}/result``.

``GET /`` (and ``/view/{id}`` for one session): the operator's live page (``service/web``): the fused cloud
coloured by confidence, the low-confidence regions with their next views, a movable map slice, live counters.
It is static and needs no token itself; it asks for one when the API answers 401.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.staticfiles import StaticFiles

from service.api.deps import LOCAL_STATION, ApiState
from service.api.errors import install_error_handlers
from service.api.guard import LoopbackOnly, TokenFirst
from service.api.routes import ROUTERS
from service.api.routes.page import WEB_STATIC
from service.api.routes.sessions import source_roots
from service.deadlines import BodyLimits
from service.jobs import JobManager
from service.live import LiveHubs, ServerMetrics
from service.sessions import SessionLimits, SessionManager
from service.settings import Settings, is_loopback_host, points_options, station_tokens
from service.web.vendor import THREE_VERSION, is_vendored

logger = logging.getLogger("scanfuse.app")
JOB_STARTS = ("/resample", "/compare", "/reconstruct")


def session_limits(settings: Settings) -> SessionLimits:
    """The quotas sessions enforce, from ``settings.server``."""
    server = settings.server
    return SessionLimits(
        max_cells_per_session=server.max_cells_per_session,
        station_queued_frame_bytes=server.station_queued_frame_bytes,
        station_disk_bytes=server.station_disk_bytes,
        max_source_passes=server.max_source_passes,
        reconnect_timeout_s=server.reconnect_timeout_s,
        max_shed_stride=server.max_shed_stride,
        shed_latency_s=server.shed_latency_s,
        shed_idle_latency_s=server.shed_idle_latency_s,
        shed_frame_share=server.shed_frame_share,
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    """The application with its own session manager; ``settings`` default to the environment."""
    settings = settings or Settings()
    if not station_tokens(settings) and not is_loopback_host(settings.server.host):
        raise ValueError(
            f"refusing to serve {settings.server.host} (SCANFUSE_SERVER__HOST) without station tokens: set "
            "SCANFUSE_TOKENS='station=token,...' or serve 127.0.0.1"
        )
    manager = SessionManager(
        queue_size=settings.server.queue_size,
        region_options=settings.regions.model_dump(),
        points_options=points_options(settings),
        data_dir=settings.data_dir,
        limits=session_limits(settings),
        kernel_sigma_cells=settings.fusion.kernel_sigma_cells,
        tracking_options=settings.tracking.model_dump(),
        planner_options=settings.planner.model_dump(),
    )
    hubs = LiveHubs(coverage_threshold=settings.regions.confidence_threshold)
    jobs = JobManager(
        folder=settings.data_dir,
        workers=settings.server.job_workers,
        max_pending=settings.server.jobs_pending,
        keep=settings.server.jobs_kept,
    )
    state = ApiState(
        settings=settings,
        tokens=station_tokens(settings),
        manager=manager,
        jobs=jobs,
        hubs=hubs,
        metrics=ServerMetrics(manager, hubs),
        source_roots=source_roots(settings),
    )
    app = FastAPI(
        title="scanfuse",
        version="0.1.0",
        lifespan=_lifespan(state),
        description=__doc__,
        generate_unique_id_function=lambda route: route.name,  # operationIds: read_session, push_frame, ...
    )
    app.state.api = state
    # Content-Length over the limit: 413 without keeping the body; a chunked body is counted as it arrives (413);
    # a body trickled byte by byte gets 408 after body_timeout_s (slowloris). See service.deadlines.
    server = settings.server
    app.add_middleware(
        BodyLimits,
        seconds=server.body_timeout_s,
        max_bytes=server.max_frame_bytes,
        max_json_bytes=server.max_json_bytes,
    )
    if not state.tokens:  # every caller is the station "local": only this machine's, and no other site's pages
        app.add_middleware(LoopbackOnly)
    # outermost: a request with a body and no known token is refused (401) before any of its body is read
    app.add_middleware(
        TokenFirst,
        tokens=state.tokens,
        seconds=server.body_timeout_s,
        drain_bytes=max(server.max_frame_bytes, server.max_json_bytes),
    )
    for router in ROUTERS:
        app.include_router(router)
    install_error_handlers(app, ROUTERS)
    if not is_vendored():
        logger.warning(
            "the live page's JavaScript (three.js %s) is not vendored: / answers 503 until `make setup` or "
            "`python -m service.web.vendor` is run",
            THREE_VERSION,
        )
    app.mount("/static", StaticFiles(directory=WEB_STATIC), name="static")
    app.openapi = lambda: _openapi_with_links(app)  # type: ignore[method-assign]
    return app


def _lifespan(state: ApiState) -> Any:
    """Restore the saved sessions and start the demo session (``server.default_session``); stop all at the end."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings, manager = state.settings, state.manager
        switch_interval = sys.getswitchinterval()  # process-wide: given back at shutdown
        sys.setswitchinterval(settings.server.gil_switch_interval_s)
        for restored in manager.restore():  # every saved session, to the state of its last acknowledged frame
            state.metrics.watch(restored)
        if settings.server.default_session:
            source: dict[str, Any] = {"kind": "oak"}  # a live camera, reopened when it comes back
            if settings.server.source == "recording":
                source = {"kind": "recording", "path": str(settings.server.default_recording()), "loop": True}
            demo = manager.create(
                station=LOCAL_STATION if not state.tokens else next(iter(state.tokens.values())),
                source=source,
                voxel_size=settings.fusion.voxel_size_m,
                fidelity=settings.fusion.fidelity,
                persist=False,  # a demo: it starts afresh with the server
            )
            state.metrics.watch(demo)
        yield
        state.jobs.close()
        state.hubs.close()
        manager.close()
        state.frame_pool.shutdown(wait=True)
        sys.setswitchinterval(switch_interval)

    return lifespan


def _openapi_with_links(app: FastAPI) -> dict[str, Any]:
    """The OpenAPI schema with links from POST /sessions (201) to every operation taking a ``session_id``, and
    from every 202 job answer to every operation taking a ``job_id`` (clients and stateful testers chain them);
    without FastAPI's own 422 answers, which routes that cannot fail validation do not give."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    paths: dict[str, dict[str, Any]] = schema.get("paths", {})
    session_links, job_links = _consumers(paths, "session_id"), _consumers(paths, "job_id")
    for path, operations in paths.items():
        for method, operation in operations.items():
            responses = operation.get("responses", {})
            if "HTTPValidationError" in str(responses.get("422", "")):  # FastAPI's, where nothing can fail
                del responses["422"]
            if path == "/sessions" and method == "post":
                responses["201"]["links"] = session_links
            elif method == "post" and path.startswith("/sessions/{session_id}") and path.endswith(JOB_STARTS):
                responses["202"]["links"] = job_links
    for name in ("HTTPValidationError", "ValidationError"):  # errors are ErrorBody (service.api.errors)
        schema.get("components", {}).get("schemas", {}).pop(name, None)
    app.openapi_schema = schema
    return schema


def _consumers(paths: dict[str, dict[str, Any]], parameter: str) -> dict[str, Any]:
    """OpenAPI links to every operation with the path parameter ``parameter``, filled from the body's ``id``."""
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
