"""``GET /sessions/{id}/next_views``: where the camera should go next, best first (``service.planning``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query

from service.api.deps import SessionDep
from service.api.errors import error_responses
from service.api.schemas import NextViewsOut
from service.planning import NoViewYet, view_to_dict

router = APIRouter(tags=["regions"])


@router.get(
    "/sessions/{session_id}/next_views", response_model=NextViewsOut, responses=error_responses(401, 404, 409, 422)
)
def read_next_views(session: SessionDep, k: Annotated[int, Query(ge=1, le=16)] = 3) -> NextViewsOut:
    """The k views that are expected to bring the most (the drop of the cells' uncertainty plus the never-observed
    space revealed, less travel), chosen together: each one's gain is what it adds to those before it."""
    try:
        views = session.next_views(k)
    except NoViewYet as exc:
        raise HTTPException(409, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(422, f"cannot plan next views: {exc}") from None
    return NextViewsOut.model_validate({"views": [view_to_dict(v) for v in views]})
