"""``GET /health``: liveness, without a token."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.schemas import HealthStatus

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthStatus)
async def health() -> HealthStatus:
    """Liveness: always answers, without a token (on the event loop: no thread pool can hold it up)."""
    return HealthStatus(status="ok")
