"""``WS /sessions/{id}/live``: a session's frame, statistics and region updates (messages and close codes:
``service.live``). The token goes in the ``Authorization`` header or, for browsers, a subprotocol
(``service.api.deps``)."""

from __future__ import annotations

from fastapi import APIRouter, WebSocket

from service.api.deps import ApiState, websocket_session
from service.live import CLOSE_BAD_REQUEST, LiveOptions, LiveRequestError, close_reason, stream

router = APIRouter(tags=["live"])


@router.websocket("/sessions/{session_id}/live")
async def live_session(websocket: WebSocket, session_id: str) -> None:
    """Live frame, statistics and region updates of a session (messages and close codes: service.live)."""
    session = await websocket_session(websocket, session_id)
    if session is None:
        return
    try:
        options = LiveOptions.from_query(websocket.query_params)
    except LiveRequestError as exc:
        await websocket.close(CLOSE_BAD_REQUEST, close_reason(str(exc)))
        return
    state: ApiState = websocket.app.state.api
    await stream(websocket, session, state.hubs, options)
