"""What the routes depend on, as FastAPI dependencies: the app's state (settings, session and job managers, live
hubs, metrics), the caller's station from its bearer token, the caller's session, and frame admission."""

from __future__ import annotations

import asyncio
import base64
import secrets
import threading
import time
from collections.abc import AsyncIterator, Callable, Generator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, TypeVar

import anyio
from fastapi import Depends, HTTPException, Request, WebSocket
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.jobs import JobManager
from service.live import CLOSE_NOT_FOUND, CLOSE_POLICY, LiveHubs, ServerMetrics, close_reason
from service.sessions import Session, SessionManager, SessionNotFound
from service.settings import Settings

LOCAL_STATION = "local"
T = TypeVar("T")

# documents the scheme in OpenAPI; the token itself is checked by current_station (auto_error would answer 403)
bearer = HTTPBearer(auto_error=False, description="a station token (SCANFUSE_TOKENS); none needed without tokens")


class FrameAdmission:
    """Sheds load before any work: a frame is refused (429) while its session already has ``limit`` frames
    queued or being received, so an overloaded server answers at once instead of reading, decoding and
    journaling frames it would refuse anyway (which made every station wait seconds for its answer)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._lock = threading.Lock()
        self._receiving: dict[str, int] = {}

    def admit(self, session: Session) -> Generator[None, None, None]:
        """Hold one of ``session``'s places while the request is handled; 429 when none is free."""
        with self._lock:
            busy = self._receiving.get(session.id, 0) + session.queue_depth
            if busy >= self.limit:
                raise HTTPException(
                    429,
                    f"session {session.id} has {busy} frames waiting or arriving (at most {self.limit}); retry later",
                    headers={"Retry-After": "1"},
                )
            self._receiving[session.id] = self._receiving.get(session.id, 0) + 1
        try:
            yield
        finally:
            with self._lock:
                left = self._receiving[session.id] - 1
                if left:
                    self._receiving[session.id] = left
                else:
                    del self._receiving[session.id]


class ReceiveClock:
    """Receive times for frames pushed without a timestamp: Unix seconds, strictly increasing per session (two
    frames in the same clock tick, or a clock stepped back, still get distinct, ordered stamps), so that a
    recording of the session pairs its poses with its frames by time as the live session did."""

    TICK_S = 1e-6  # the journal stores nanoseconds: a microsecond apart survives the rounding

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}

    def stamp(self, session_id: str) -> float:
        with self._lock:
            now = max(time.time(), self._last.get(session_id, 0.0) + self.TICK_S)
            self._last[session_id] = now
            return now

    def forget(self, session_id: str) -> None:
        with self._lock:
            self._last.pop(session_id, None)


@dataclass
class ApiState:
    """Everything one app's routes share (``app.state.api``)."""

    settings: Settings
    tokens: dict[str, str]
    manager: SessionManager
    jobs: JobManager
    hubs: LiveHubs
    metrics: ServerMetrics
    source_roots: list[Path]
    admission: FrameAdmission = field(init=False)
    clock: ReceiveClock = field(init=False, default_factory=ReceiveClock)
    frame_pool: ThreadPoolExecutor = field(init=False)
    heavy_reads: anyio.CapacityLimiter = field(init=False)  # a session's whole cloud: a few at once

    def __post_init__(self) -> None:
        self.admission = FrameAdmission(self.settings.server.queue_size)
        # frames are decoded and journaled on their own threads: the sync routes' shared pool (anyio's 40), busy
        # with slow cloud or map answers, never holds up a push
        self.frame_pool = ThreadPoolExecutor(self.settings.server.frame_workers, thread_name_prefix="frame")
        self.heavy_reads = anyio.CapacityLimiter(4)

    async def in_frame_pool(self, work: Callable[[], T]) -> T:
        """``work()`` on the frame pool, awaited."""
        return await asyncio.get_running_loop().run_in_executor(self.frame_pool, work)


# the dependencies are async (cheap, on the event loop): sync ones would each wait for a thread of the shared
# pool, where slow sync routes (a large cloud as JSON) would hold up every push and request behind them


async def api_state(request: Request) -> ApiState:
    state: ApiState = request.app.state.api
    return state


State = Annotated[ApiState, Depends(api_state)]


def token_station(tokens: dict[str, str], token: bytes) -> str | None:
    """The station of ``token``, its bytes as sent, or None. Compared as bytes (``compare_digest`` refuses
    ``str`` with characters beyond ASCII), in constant time, against every known token."""
    found = None
    for known, name in tokens.items():
        if secrets.compare_digest(known.encode(), token):
            found = name
    return found


def header_bytes(value: str) -> bytes:
    """A header value's bytes as they were sent (ASGI servers decode headers as latin-1)."""
    return value.encode("latin-1", errors="replace")


async def current_station(
    state: State, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> str:
    """The station a request's bearer token belongs to; 401 without a known token."""
    if not state.tokens:
        return LOCAL_STATION
    if credentials is None or not credentials.credentials:
        raise HTTPException(401, "missing bearer token", headers={"WWW-Authenticate": "Bearer"})
    name = token_station(state.tokens, header_bytes(credentials.credentials))
    if name is None:
        raise HTTPException(401, "unknown token", headers={"WWW-Authenticate": "Bearer"})
    return name


TOKEN_SUBPROTOCOL = "scanfuse"  # offered with "scanfuse.token.<the token's bytes in base64url>" (browsers)
TOKEN_SUBPROTOCOL_PREFIX = "scanfuse.token."


def websocket_station(websocket: WebSocket) -> str | None:
    """The station of a WebSocket's token: the ``Authorization: Bearer`` header, a subprotocol
    ``scanfuse.token.<base64url>`` (browsers: nothing in the URL) or the ``token`` query parameter (kept for
    older clients); None without a known one."""
    tokens: dict[str, str] = websocket.app.state.api.tokens
    if not tokens:
        return LOCAL_STATION
    scheme, _, token = websocket.headers.get("authorization", "").partition(" ")
    if scheme.lower() == "bearer" and token:
        return token_station(tokens, header_bytes(token))
    for protocol in websocket.scope.get("subprotocols", []):
        if protocol.startswith(TOKEN_SUBPROTOCOL_PREFIX):
            encoded = protocol[len(TOKEN_SUBPROTOCOL_PREFIX) :]
            try:
                raw = base64.urlsafe_b64decode(encoded + "=" * (-len(encoded) % 4))
            except ValueError:  # binascii.Error
                return None
            return token_station(tokens, raw)
    token = websocket.query_params.get("token", "")  # percent-decoded as UTF-8
    return token_station(tokens, token.encode("utf-8", errors="replace")) if token else None


async def websocket_session(websocket: WebSocket, session_id: str) -> Session | None:
    """Accept a WebSocket on one of the caller's sessions: the session, or None once the socket is closed with
    the live stream's codes (1008: no known token; 4404: no such session of the caller's)."""
    offered = websocket.scope.get("subprotocols", [])
    # accepted before the checks: browsers see a close code and reason, not a refusal; a browser that offered
    # subprotocols fails the connection unless one is chosen
    await websocket.accept(subprotocol=TOKEN_SUBPROTOCOL if TOKEN_SUBPROTOCOL in offered else None)
    who = websocket_station(websocket)
    if who is None:
        await websocket.close(CLOSE_POLICY, "missing or unknown token")
        return None
    state: ApiState = websocket.app.state.api
    try:
        return state.manager.get(session_id, station=who)
    except SessionNotFound:
        await websocket.close(CLOSE_NOT_FOUND, close_reason(f"no session {session_id!r}"))
        return None


Station = Annotated[str, Depends(current_station)]


async def session_of(session_id: str, state: State, who: Station) -> Session:
    """The caller's session ``session_id``; 404 when it does not exist or belongs to another station."""
    try:
        return state.manager.get(session_id, station=who)
    except SessionNotFound:
        raise HTTPException(404, f"no session {session_id!r}") from None


SessionDep = Annotated[Session, Depends(session_of)]


async def admitted_frame(session: SessionDep, state: State) -> AsyncIterator[None]:
    """A place for one more frame of ``session`` (429 when its queue and the frames arriving fill it)."""
    place = state.admission.admit(session)
    next(place)  # 429 here when no place is free
    try:
        yield
    finally:
        place.close()  # gives the place back


Admitted = Annotated[None, Depends(admitted_frame)]
