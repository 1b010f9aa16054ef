"""What is checked of a request before any of it is read: its bearer token, when it has a body.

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

BODY_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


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
        data = json.dumps({"detail": detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 401,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(data)).encode()),
                    (b"www-authenticate", b"Bearer"),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": data})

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
