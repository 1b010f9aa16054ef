"""One router per resource of the HTTP API; ``service.api.app`` includes them all."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.routes import (
    cloud,
    frames,
    health,
    ingest,
    jobs,
    live,
    maps,
    metrics,
    next_views,
    page,
    regions,
    sessions,
)

ROUTERS: tuple[APIRouter, ...] = tuple(
    module.router
    for module in (health, sessions, frames, ingest, cloud, regions, next_views, maps, jobs, live, metrics, page)
)
