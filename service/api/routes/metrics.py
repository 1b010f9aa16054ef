"""``GET /metrics``: the caller's sessions in the Prometheus text format (``service.live.metrics``)."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST

from service.api.deps import State, Station
from service.api.errors import error_responses

router = APIRouter(tags=["metrics"])


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {"content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}}, "description": "Prometheus text"},
        **error_responses(401),
    },
)
def read_metrics(state: State, who: Station) -> Response:
    """Prometheus text format: frames received, integrated and rejected, queue depth and live clients per
    session, sessions by state, and a histogram of push-to-fused latency, for the caller's sessions."""
    return Response(state.metrics.exposition(who), media_type=CONTENT_TYPE_LATEST)
