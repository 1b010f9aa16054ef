"""``WS /sessions/{id}/live``: a session's frame, statistics and region updates (messages and close codes:
``service.live``). The token goes in the ``Authorization`` header or, for browsers, a subprotocol
(``service.api.deps``)."""

from __future__ import annotations

from fastapi import APIRouter, WebSocket

from service.api.deps import TOKEN_SUBPROTOCOL, ApiState, websocket_station
from service.live import (
    CLOSE_BAD_REQUEST,
    CLOSE_NOT_FOUND,
    CLOSE_POLICY,
    LiveOptions,
    LiveRequestError,
    close_reason,
    stream,
)
from service.sessions import SessionNotFound

router = APIRouter(tags=["live"])


@router.websocket("/sessions/{session_id}/live")
async def live_session(websocket: WebSocket, session_id: str) -> None:
    """Live frame, statistics and region updates of a session (messages and close codes: service.live)."""
    offered = websocket.scope.get("subprotocols", [])
    # before the checks: browsers see a close code and reason, not a refusal; a browser that offered subprotocols
    # fails the connection unless one is chosen
    await websocket.accept(subprotocol=TOKEN_SUBPROTOCOL if TOKEN_SUBPROTOCOL in offered else None)
    who = websocket_station(websocket)
    if who is None:
        await websocket.close(CLOSE_POLICY, "missing or unknown token")
        return
    try:
        options = LiveOptions.from_query(websocket.query_params)
    except LiveRequestError as exc:
        await websocket.close(CLOSE_BAD_REQUEST, close_reason(str(exc)))
        return
    state: ApiState = websocket.app.state.api
    try:
        session = state.manager.get(session_id, station=who)
    except SessionNotFound:
        await websocket.close(CLOSE_NOT_FOUND, close_reason(f"no session {session_id!r}"))
        return
    await stream(websocket, session, state.hubs, options)
