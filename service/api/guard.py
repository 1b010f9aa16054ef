"""What is checked of a request before any of it is read: its bearer token, when it has a body; and, without
station tokens, that it comes from this machine (:class:`LoopbackOnly`).

FastAPI reads and parses a request's body before it runs the route's dependencies, so a token checked by a
dependency (``service.api.deps.current_station``) is checked only after an unauthenticated client made the
server parse up to the body limit of JSON. :class:`TokenFirst` refuses such a request (401) from its headers
alone; the body is drained unread, so the client reads the answer rather than a broken pipe.
"""

from __future__ import annotations

import asyncio
import json
import time

from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.deps import header_bytes, token_station
from service.settings import is_loopback_host

BODY_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class LoopbackOnly:
    """ASGI middleware for the no-token mode (every caller is the station ``local``): a request is served only
    when its peer is a loopback address, its ``Host`` a loopback name (a page of another site whose name was
    rebound to 127.0.0.1 sends its own name: DNS rebinding) and, on WebSockets and requests that change state,
    its ``Origin`` (when sent) a loopback origin (another site's page in the operator's browser). Otherwise 403
    (a WebSocket: refused before it opens, which the client sees as 403)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        problem = loopback_problem(scope)
        if problem is None:
            await self.app(scope, receive, send)
        elif scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": problem[:120]})
        else:
            await _send_json(send, 403, problem, [])


def loopback_problem(scope: Scope) -> str | None:
    """Why a request may not be served without station tokens, or None."""
    client = scope.get("client")
    if client is not None and not is_loopback_host(str(client[0])):
        return f"without station tokens (SCANFUSE_TOKENS) only this machine is served, not {client[0]}"
    headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
    host = headers.get("host", "")
    if not is_loopback_host(_host_name(host)):
        return f"Host {host[:80]!r} is not a loopback name (without station tokens only this machine is served)"
    origin = headers.get("origin")
    if origin is not None and (scope["type"] == "websocket" or scope["method"] not in SAFE_METHODS):
        scheme, sep, rest = origin.partition("://")
        if not sep or scheme not in ("http", "https") or not is_loopback_host(_host_name(rest)):
            return f"Origin {origin[:80]!r} is not a page of this machine (without station tokens)"
    return None


def _host_name(authority: str) -> str:
    """The host of ``name[:port]`` or ``[v6]:port``."""
    if authority.startswith("["):
        return authority[1 : authority.find("]")] if "]" in authority else authority
    return authority.rsplit(":", 1)[0] if authority.count(":") == 1 else authority


class TokenFirst:
    """ASGI middleware: a request with a body and without a known bearer token is answered 401 before its body
    is read (at most ``drain_bytes`` of it are read and thrown away within ``seconds``, then the connection is
    closed). Requests without a body, and every request when ``tokens`` is empty, go on unchanged: the routes'
    own dependencies answer them."""

    def __init__(self, app: ASGIApp, *, tokens: dict[str, str], seconds: float, drain_bytes: int) -> None:
        self.app = app
        self.tokens = tokens
        self.seconds = seconds
        self.drain_bytes = drain_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.tokens or not _has_body(scope) or self._station(scope) is not None:
            await self.app(scope, receive, send)
            return
        await self._drain(receive)
        detail = "missing bearer token" if not _authorization(scope) else "unknown token"
        await _send_json(send, 401, detail, [(b"www-authenticate", b"Bearer"), (b"connection", b"close")])

    def _station(self, scope: Scope) -> str | None:
        scheme, _, token = _authorization(scope).partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            return None
        return token_station(self.tokens, header_bytes(token.strip()))

    async def _drain(self, receive: Receive) -> None:
        """Read and drop the body, up to ``drain_bytes`` and ``seconds``."""
        deadline, read = time.monotonic() + self.seconds, 0
        while read <= self.drain_bytes:
            try:
                message = await asyncio.wait_for(receive(), timeout=max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                return
            read += len(message.get("body", b""))
            if message["type"] != "http.request" or not message.get("more_body", False):
                return


def _authorization(scope: Scope) -> str:
    raw = next((v for k, v in scope["headers"] if k == b"authorization"), b"")
    return raw.decode("latin-1").strip()


def _has_body(scope: Scope) -> bool:
    headers = dict(scope["headers"])
    length = headers.get(b"content-length", b"").strip()
    return scope["method"] in BODY_METHODS and (b"transfer-encoding" in headers or length not in (b"", b"0"))


async def _send_json(send: Send, status: int, detail: str, headers: list[tuple[bytes, bytes]]) -> None:
    data = json.dumps({"detail": detail}).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode()), *headers]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": data})
