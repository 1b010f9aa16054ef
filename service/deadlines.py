"""Deadlines against slow clients (slowloris): request headers and request bodies must arrive in time.

uvicorn waits for a request's headers and body for as long as the client keeps the connection open, so a
client trickling one byte every few seconds holds a connection (and a body read) forever. Two guards:

- :func:`header_deadline_protocol`: uvicorn's h11 protocol with a deadline on the request line and headers,
  counted from the connection (or the end of the previous response); past it the server answers
  ``408 Request Timeout`` and closes the connection (``scanfuse serve`` installs it);
- :class:`BodyLimits`: an ASGI middleware giving a request's body a deadline counted from the request's
  start; past it the request is answered ``408`` with a JSON ``detail`` and the connection is closed. It also
  refuses bodies over the size limit (413): from the Content-Length, or counted as they arrive (chunked).
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

from fastapi import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

MAX_HEADER_BYTES = 16 * 1024  # request line and headers (h11's own limit for headers that arrive in pieces)


class BodyTimeout(HTTPException):
    """The request body did not arrive within the deadline (answered 408)."""

    def __init__(self, seconds: float) -> None:
        super().__init__(408, f"the request body did not arrive within {seconds:g} s", headers={"Connection": "close"})


class BodyTooLarge(HTTPException):
    """A request body (chunked, without Content-Length) grew past the limit (answered 413)."""

    def __init__(self, limit: int, setting: str) -> None:
        detail = f"request body exceeds the limit of {limit} bytes ({setting})"
        super().__init__(413, detail, headers={"Connection": "close"})


class BodyLimits:
    """ASGI middleware on request bodies: a declared Content-Length over the limit is answered 413 without
    keeping the body (it is drained, so the client reads the answer rather than a broken pipe); a body without
    one (chunked) is counted as it arrives (413 past the limit); and a body must be complete within
    ``seconds`` of the request's start (408). Frames (``POST .../frames``) may have ``max_bytes``, every other
    body (JSON) ``max_json_bytes``: parsing JSON costs far more memory and time per byte than a frame."""

    def __init__(self, app: ASGIApp, *, seconds: float, max_bytes: int, max_json_bytes: int | None = None) -> None:
        max_json_bytes = max_bytes if max_json_bytes is None else max_json_bytes
        if not seconds > 0 or max_bytes < 1 or max_json_bytes < 1:
            raise ValueError(
                f"the body deadline and size limits must be positive, got {seconds!r}, {max_bytes!r}, "
                f"{max_json_bytes!r}"
            )
        self.app = app
        self.seconds = seconds
        self.max_bytes = max_bytes
        self.max_json_bytes = max_json_bytes

    def limit_of(self, path: str) -> tuple[int, str]:
        """(bytes, setting) of the body limit of a request to ``path``."""
        if path.endswith("/frames"):
            return self.max_bytes, "SCANFUSE_SERVER__MAX_FRAME_BYTES"
        return self.max_json_bytes, "SCANFUSE_SERVER__MAX_JSON_BYTES"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        deadline = time.monotonic() + self.seconds
        body_done = False
        started = False
        received = 0
        declared = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"content-length"), None)
        limit, setting = self.limit_of(scope["path"])

        async def timed_receive() -> Message:
            nonlocal body_done, received
            if body_done:
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), timeout=max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                raise BodyTimeout(self.seconds) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit and declared is None:
                    raise BodyTooLarge(limit, setting)
            if message["type"] != "http.request" or not message.get("more_body", False):
                body_done = True
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        if declared is not None and (not declared.isdigit() or int(declared) > limit):
            detail = f"request body of {declared} bytes exceeds the limit of {limit} bytes ({setting})"
            try:
                while not body_done:
                    await timed_receive()
            except BodyTimeout:
                pass
            await _send_json(send, 413, {"detail": detail}, {"connection": "close"})
            return
        try:
            await self.app(scope, timed_receive, tracking_send)
        except (BodyTimeout, BodyTooLarge) as exc:  # raised where no handler answered it
            if started:
                raise
            await _send_json(send, exc.status_code, {"detail": exc.detail}, {"connection": "close"})


async def _send_json(send: Send, status: int, body: dict[str, Any], headers: dict[str, str]) -> None:
    data = json.dumps(body).encode()
    raw_headers = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]
    raw_headers += [(k.encode(), v.encode()) for k, v in headers.items()]
    await send({"type": "http.response.start", "status": status, "headers": raw_headers})
    await send({"type": "http.response.body", "body": data})


def header_deadline_protocol(seconds: float) -> type[asyncio.Protocol]:
    """uvicorn's h11 protocol, answering 408 and closing when a request's headers take over ``seconds``, and
    431 when they exceed ``MAX_HEADER_BYTES``."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    if not seconds > 0:
        raise ValueError(f"the header deadline must be positive, got {seconds!r}")
    detail = f"request headers not received within {seconds:g} s\n".encode()
    refusal = (
        b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\nconnection: close\r\n"
        + f"content-length: {len(detail)}\r\n\r\n".encode()
        + detail
    )

    too_large_detail = f"request headers exceed {MAX_HEADER_BYTES} bytes\n".encode()
    too_large = (
        b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-type: text/plain; charset=utf-8\r\n"
        + f"connection: close\r\ncontent-length: {len(too_large_detail)}\r\n\r\n".encode()
        + too_large_detail
    )

    class HeaderDeadlineProtocol(H11Protocol):
        """H11Protocol with a deadline on each request's line and headers."""

        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm_header_timer()

        def data_received(self, data: bytes) -> None:
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                # h11 bounds only headers that arrive in pieces; headers sent whole are bounded here
                pending = bytes(self.conn.trailing_data[0]) + data
                end = pending.find(b"\r\n\r\n")
                if end > MAX_HEADER_BYTES or (end < 0 and len(pending) > MAX_HEADER_BYTES):
                    self.logger.warning("request headers over %d bytes: refused with 431", MAX_HEADER_BYTES)
                    self._cancel_header_timer()
                    self.transport.write(too_large)
                    self.transport.close()
                    return
            super().data_received(data)

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_header_timer()
            super().connection_lost(exc)

        def handle_events(self) -> None:
            super().handle_events()
            if self.conn.their_state is not h11.IDLE and self.conn.our_state is not h11.DONE:
                self._cancel_header_timer()  # a request's headers are in: the body deadline takes over

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm_header_timer()  # the next request on this keep-alive connection, or an unread body

        def _arm_header_timer(self) -> None:
            self._cancel_header_timer()
            self._header_timer = self.loop.call_later(seconds, self._headers_too_slow)

        def _cancel_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_too_slow(self) -> None:
            self._header_timer = None
            if self.transport.is_closing():
                return
            if self.conn.their_state is h11.IDLE:
                self.logger.warning("request headers not received within %g s: connection closed with 408", seconds)
                self.transport.write(refusal)
                self.transport.close()
            elif self.conn.our_state is h11.DONE:  # answered, but the client still trickles the request's body
                self.transport.close()

    return HeaderDeadlineProtocol
