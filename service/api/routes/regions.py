"""``GET /sessions/{id}/regions``: the low-confidence regions of a session's cloud, best first."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from service.api.deps import SessionDep
from service.api.errors import error_responses
from service.api.schemas import RegionOut
from service.outputs import region_to_dict

router = APIRouter(tags=["regions"])


@router.get("/sessions/{session_id}/regions", response_model=list[RegionOut], responses=error_responses(401, 404, 422))
def read_regions(session: SessionDep, limit: Annotated[int, Query(ge=1, le=10_000)] = 50) -> list[RegionOut]:
    """The low-confidence regions, best first, each with a suggested camera position and target."""
    return [RegionOut.model_validate(region_to_dict(r)) for r in session.regions()[:limit]]
