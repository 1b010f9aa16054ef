"""``GET /health``: liveness, without a token."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.schemas import HealthStatus

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthStatus)
def health() -> HealthStatus:
    """Liveness: always answers, without a token."""
    return HealthStatus(status="ok")
