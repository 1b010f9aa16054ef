"""``scanfuse stream``: a scanning station's client. It reads any source (a connected OAK, a recording, a dataset
folder) and pushes its frames into a session of a ``scanfuse serve`` as DepthAI ImgFrame messages, by default
over one ``WS /sessions/{id}/ingest`` (``--transport post``: one ``POST /sessions/{id}/frames`` at a time on one
kept-alive connection):

- the stream keeps up to ``--window`` frames in the server's hands (at most the session's queue size, which the
  acknowledgements say): sent and not yet acknowledged, plus those the last acknowledgement said wait in the
  session's queue (its ``queue_depth``). The frames that arrive together share the journal's commit (group
  commit), and a station alone on its session is refused for a full queue only when it sends with nothing in
  flight (no newer queue depth can come) into a queue that is still full;
- back-pressure: a 429 or 503 is waited out for its Retry-After (over the stream, a full queue's says when a
  place is expected to free: tens of milliseconds, not the POST header's whole second), then the same frame is
  sent again. Over the stream, the frames sent after a refused one are answered first; the refused ones are then
  sent again, in order, so they are fused a few frames late;
- a server that goes away (restart, crash) is waited for up to ``--reconnect-timeout``; then the session's
  ``frames_received`` (every frame the server journaled, acknowledged or not) says which of the frames in flight
  arrived (the server journals a stream's frames in the order sent), so no frame is sent twice and none is
  skipped. This holds while no other client pushes into the session, and over the stream while no refusal's
  answer is lost with the connection;
- its rate and the push -> acknowledgement latency are on the progress line and in the last line.
"""

from __future__ import annotations

import argparse
import http.client
import itertools
import json
import os
import struct
import sys
import time
import urllib.parse
from collections import deque
from collections.abc import Iterable, Sized
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.cli.common import Commands, fail

if TYPE_CHECKING:
    from ingest import DepthFrame

NAME = "scanfuse stream"
PROTOBUF = "application/x-protobuf"
RETRY_S = 0.5  # between attempts to reach a server that went away
ANSWER_TIMEOUT_S = 1.0  # the ingest stream's wait for an answer between looks at the time
# close codes of a server going away (shutdown, restart, overload): the stream is opened again once it is back. A
# server that dies closes none (the connection just ends); any other code (1008: no known token, 4404: no such
# session, 1011: an error in the server) ends the stream
CLOSE_AWAY = (1001, 1012, 1013)


def add_parser(commands: Commands) -> None:
    parser = commands.add_parser(
        "stream", help="push a source's frames into a server's session (back-pressure, resumes after a restart)"
    )
    parser.add_argument(
        "source", nargs="?", default=None, help="a recording or dataset folder, or 'oak' (default: shipped recording)"
    )
    parser.add_argument("--server", required=True, help="the server's base URL, e.g. http://127.0.0.1:8000")
    parser.add_argument("--token", default=None, help="the station's token (default: $SCANFUSE_TOKEN)")
    parser.add_argument("--session", default=None, help="push into this session (default: create a push session)")
    parser.add_argument("--voxel", type=float, default=None, help="cell size of a created session, metres")
    parser.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    parser.add_argument("--no-poses", action="store_true", help="send the frames without their poses (tracking)")
    parser.add_argument(
        "--transport",
        choices=["ws", "post"],
        default="ws",
        help="ws: frames over one WebSocket, several in flight (default); post: one POST per frame, answered first",
    )
    parser.add_argument(
        "--window",
        type=int,
        default=2,
        help="ws: frames at most in the server's hands, unacknowledged or queued (default 2; the session's queue "
        "size caps it). Fewer in the server's hands is less latency; a network whose round trip passes ~25 ms "
        "needs more to keep up with 30 frames/s (twice 30 x (round trip + 20 ms) frames)",
    )
    parser.add_argument(
        "--reconnect-timeout", type=float, default=60.0, help="seconds to wait for a server that went away"
    )
    parser.set_defaults(func=run)


class StreamError(Exception):
    """The server refused something for good (the message says what), or stayed away."""


@dataclass
class Station:
    """One session of one server, over one HTTP connection (reopened when the server went away)."""

    server: str
    token: str | None
    reconnect_timeout_s: float
    reconnects: int = 0
    refusals: int = 0  # 429 / 503 answers waited out (the frame then sent again)
    latencies: list[float] = field(default_factory=list)
    _connection: http.client.HTTPConnection | None = None

    def __post_init__(self) -> None:
        url = urllib.parse.urlsplit(self.server)
        if url.scheme not in ("http", "https") or not url.hostname:
            raise ValueError(f"--server must be an http(s) URL such as http://127.0.0.1:8000, got {self.server!r}")
        self._url = url

    def request(
        self, method: str, path: str, body: bytes | None = None, content_type: str | None = None, *, raw: bool = False
    ) -> Any:
        """(status, headers, decoded JSON or None; with ``raw`` the body's bytes) of one request; OSError /
        HTTPException when the server is away."""
        if self._connection is None:
            kind = http.client.HTTPSConnection if self._url.scheme == "https" else http.client.HTTPConnection
            self._connection = kind(self._url.hostname or "", self._url.port, timeout=30)
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        if content_type:
            headers["Content-Type"] = content_type
        try:
            self._connection.request(method, self._url.path.rstrip("/") + path, body=body, headers=headers)
            response = self._connection.getresponse()
            raw_body = response.read()
        except (OSError, http.client.HTTPException):
            self._connection.close()
            self._connection = None
            raise
        if raw:
            return response.status, response.headers, raw_body
        try:
            data = json.loads(raw_body) if raw_body else None
        except ValueError:
            data = None
        return response.status, response.headers, data

    def call(
        self, method: str, path: str, body: bytes | None = None, content_type: str | None = None, *, resend: bool = True
    ) -> Any:
        """``request``, waiting out 429 / 503 (Retry-After) and a server that went away (``reconnect_timeout_s``);
        (status, data) of the answer. Without ``resend`` (a frame: sending it twice would fuse it twice), a
        request the server may or may not have taken before it went away is not sent again: once the server
        answers again, (None, None) says so, and the caller asks the server what it holds."""
        away_since: float | None = None
        while True:
            try:
                status, headers, data = self.request(method, path, body, content_type)
            except (OSError, http.client.HTTPException) as exc:
                if resend:
                    away_since = self.wait_while_away(away_since, exc)
                    continue
                self.wait_until_back(exc)
                return None, None
            if away_since is not None:
                self.reconnects += 1
            if status in (429, 503):
                self.refusals += 1
                time.sleep(_retry_after(headers))
                continue
            return status, data

    def ingest_url(self, session: str) -> str:
        """The WebSocket URL of ``WS /sessions/{session}/ingest`` on this server."""
        scheme = "wss" if self._url.scheme == "https" else "ws"
        path = self._url.path.rstrip("/")
        return f"{scheme}://{self._url.netloc}{path}/sessions/{urllib.parse.quote(session)}/ingest"

    def wait_while_away(self, away_since: float | None, error: Exception) -> float:
        now = time.monotonic()
        away_since = now if away_since is None else away_since
        if now - away_since > self.reconnect_timeout_s:
            raise StreamError(f"{self.server} has not answered for {self.reconnect_timeout_s:g} s ({error})")
        time.sleep(RETRY_S)
        return away_since

    def wait_until_back(self, error: Exception) -> None:
        away_since: float | None = None
        while True:
            try:
                if self.request("GET", "/health")[0] == 200:
                    self.reconnects += 1
                    return
            except (OSError, http.client.HTTPException) as exc:
                error = exc
            away_since = self.wait_while_away(away_since, error)


def run(args: argparse.Namespace) -> int:
    from ingest import IngestError, open_source
    from ingest.sample_data import DEFAULT_RECORDING, sample_path
    from service.applications import frame_source_kind
    from service.cli.progress import Progress

    token = args.token if args.token is not None else os.environ.get("SCANFUSE_TOKEN")
    try:
        station = Station(server=args.server, token=token, reconnect_timeout_s=args.reconnect_timeout)
        if args.source == "oak":
            frames: Iterable[Any] = open_source("oak")
        else:
            path = Path(args.source) if args.source is not None else sample_path(DEFAULT_RECORDING)
            frames = open_source(frame_source_kind(path), path=path)
        total = len(frames) if isinstance(frames, Sized) else getattr(frames, "frame_count", None)
        if args.window < 1:
            raise ValueError(f"--window must be at least 1, got {args.window}")
        if args.frames is not None:
            total = min(total, args.frames) if total is not None else args.frames
        session, base = _session(station, args)
        sys.stdout.write(f"{NAME}: session {session} on {args.server}\n")
        sys.stdout.flush()
        start = time.perf_counter()
        with Progress(NAME, total=total) as progress:
            chosen = itertools.islice(frames, args.frames)
            if args.transport == "ws":
                stream = FrameStream(station, session, base, window=args.window, progress=progress)
                sent = stream.push_all(chosen, no_poses=args.no_poses)
            else:
                sent = _push_all(station, session, base, chosen, no_poses=args.no_poses, progress=progress)
    except (IngestError, StreamError, ValueError) as exc:
        return fail(NAME, str(exc))
    seconds = time.perf_counter() - start
    latencies = sorted(station.latencies)
    p50 = latencies[len(latencies) // 2] if latencies else 0.0
    p99 = latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))] if latencies else 0.0
    sys.stdout.write(
        f"done: {sent} frames acknowledged in {seconds:.1f} s ({sent / max(seconds, 1e-9):.1f} frames/s), push -> "
        f"acknowledged p50 {p50 * 1000:.0f} ms, p99 {p99 * 1000:.0f} ms, {station.refusals} refusals waited out, "
        f"{station.reconnects} reconnects\n"
    )
    return 0


def _session(station: Station, args: argparse.Namespace) -> tuple[str, int]:
    """(session id, frames it had received before this stream)."""
    if args.session is None:
        body: dict[str, Any] = {"source": {"kind": "push"}}
        if args.voxel is not None:
            body["voxel_size_m"] = args.voxel
        status, data = station.call("POST", "/sessions", json.dumps(body).encode(), "application/json")
        if status != 201:
            raise StreamError(f"cannot create a session: {status} {_detail(data)}")
        return str(data["id"]), 0
    return str(args.session), _received(station, str(args.session))


def _received(station: Station, session: str) -> int:
    status, data = station.call("GET", f"/sessions/{urllib.parse.quote(session)}")
    if status != 200:
        raise StreamError(f"session {session}: {status} {_detail(data)}")
    return int(data["frames_received"])


def _push_all(
    station: Station, session: str, base: int, frames: Iterable[DepthFrame], *, no_poses: bool, progress: Any
) -> int:
    """Push every frame once, in order; returns how many this stream has had acknowledged (or journaled)."""
    from ingest.frame_codecs import encode_img_frame

    done = 0  # frames of this stream the server holds
    path = f"/sessions/{urllib.parse.quote(session)}/frames"
    for index, frame in enumerate(frames):
        if index < done:
            continue  # journaled before a restart, its acknowledgement lost on the way
        query = _query(frame, no_poses=no_poses)
        body = encode_img_frame(frame)
        while True:
            sent_at = time.perf_counter()
            status, data = station.call("POST", f"{path}?{query}", body, PROTOBUF, resend=False)
            if status is not None:
                break
            # the server went away with this frame in flight: what it journaled says whether it arrived
            done = _received(station, session) - base
            if index < done:
                break
        if status is None:
            progress.step(accepted=True)
            continue  # journaled before the server went away; its acknowledgement was lost
        if status != 202:
            raise StreamError(f"frame #{frame.seq} refused: {status} {_detail(data)}")
        station.latencies.append(time.perf_counter() - sent_at)
        done = index + 1
        progress.step(accepted=True)
    return done


@dataclass
class _Sent:
    """One frame of the stream: its place in the source and its message (header and ImgFrame)."""

    index: int
    seq: int
    message: bytes
    sent_at: float = 0.0


class FrameStream:
    """This stream's frames over ``WS /sessions/{id}/ingest`` (the module's docstring): sent in order, up to
    ``window`` in the server's hands; the answers come in the order sent."""

    def __init__(self, station: Station, session: str, base: int, *, window: int, progress: Any) -> None:
        self.station, self.session, self.base, self.window, self.progress = station, session, base, window, progress
        self.held = 0  # frames of this stream the server holds: acknowledged, or journaled before a restart
        self._in_flight: deque[_Sent] = deque()  # sent, not answered, in the order sent
        self._to_send: deque[_Sent] = deque()  # in order: frames refused or cut off, then the next one
        self._refused: list[_Sent] = []  # refused with 429 / 503: sent again once the frames in flight are answered
        self._retry_at = 0.0
        self._queued = 0  # the session's queue depth the last acknowledgement said
        self._queue_size = window  # the session's queue size, once an acknowledgement said it
        self._ws: Any = None
        self._url = station.ingest_url(session)

    def push_all(self, frames: Iterable[DepthFrame], *, no_poses: bool) -> int:
        """Push every frame once, then wait for every answer; returns how many the server holds."""
        from ingest.frame_codecs import encode_img_frame

        try:
            for index, frame in enumerate(frames):
                header = json.dumps(_header(frame, no_poses=no_poses)).encode()
                body = struct.pack(">I", len(header)) + header + encode_img_frame(frame)
                self._to_send.append(_Sent(index, int(frame.seq), body))
                self._pump(until_sent=True)
            self._pump(until_sent=False)
        finally:
            if self._ws is not None:
                self._ws.close()
        return self.held

    def _pump(self, *, until_sent: bool) -> None:
        """Send what waits as the window allows, reading answers meanwhile; return once it is all sent
        (``until_sent``) or all answered."""
        while self._to_send or self._refused or (not until_sent and self._in_flight):
            if self._to_send and not self._refused and self._room():
                self._send(self._to_send.popleft())
            elif self._in_flight:
                self._answer()
            else:  # refused, with nothing in flight: their Retry-After, then again in order before the rest
                time.sleep(max(0.0, self._retry_at - time.monotonic()))
                self._to_send.extendleft(reversed(self._refused))
                self._refused.clear()

    def _room(self) -> bool:
        # the queue depth is as of the last acknowledgement: with nothing in flight no newer one can come, and the
        # queue only drains until the next frame arrives
        return not self._in_flight or len(self._in_flight) + self._queued < min(self.window, self._queue_size)

    def _send(self, item: _Sent) -> None:
        from websockets.exceptions import ConnectionClosed

        if self._ws is None:
            self._connect()
        item.sent_at = time.perf_counter()
        try:
            self._ws.send(item.message)
        except (ConnectionClosed, OSError) as exc:
            self._to_send.appendleft(item)
            self._lost(exc)
            return
        self._in_flight.append(item)

    def _answer(self) -> None:
        """Read the next answer: it is the first frame in flight's."""
        from websockets.exceptions import ConnectionClosed

        silent_since = time.monotonic()
        while True:
            try:
                text = self._ws.recv(timeout=ANSWER_TIMEOUT_S)
                break
            except (ConnectionClosed, OSError) as exc:
                self._lost(exc)
                return
            except TimeoutError:  # a server that is alive but far behind: the frames in flight are still its own
                if time.monotonic() - silent_since > self.station.reconnect_timeout_s:
                    raise StreamError(
                        f"{self.station.server} has not answered a frame for {self.station.reconnect_timeout_s:g} s"
                    ) from None
        try:
            answer = json.loads(text)
            kind = answer["type"]
        except (TypeError, ValueError, KeyError):
            raise StreamError(f"the server's ingest stream answered {str(text)[:200]!r}, not an ack") from None
        item = self._in_flight.popleft()
        if kind == "ack":
            self.station.latencies.append(time.perf_counter() - item.sent_at)
            self._queued = int(answer.get("queue_depth", 0))
            self._queue_size = max(1, int(answer.get("queue_size", self.window)))
            self.held += 1
            self.progress.step(accepted=True)
        elif kind == "refused" and answer.get("status") in (429, 503):
            self.station.refusals += 1
            self._refused.append(item)
            wait = float(answer.get("retry_after_s") or 1.0)
            self._retry_at = max(self._retry_at, time.monotonic() + min(max(wait, 0.05), 30.0))
        else:
            raise StreamError(f"frame #{item.seq} refused: {answer.get('status')} {answer.get('detail', '')}")

    def _connect(self) -> None:
        """Open the stream, waiting for a server that is away (up to the station's reconnect timeout)."""
        from websockets.exceptions import InvalidHandshake
        from websockets.sync.client import connect

        headers = {"Authorization": f"Bearer {self.station.token}"} if self.station.token else {}
        away_since: float | None = None
        while True:
            try:
                self._ws = connect(self._url, additional_headers=headers, max_size=2**20, open_timeout=30)
                return
            except (OSError, TimeoutError, InvalidHandshake) as exc:
                away_since = self.station.wait_while_away(away_since, exc)

    def _lost(self, error: Exception) -> None:
        """The stream ended under us: a refusal for good, or the server went away. Once it answers again, the
        session's ``frames_received`` says how many of the frames in flight it journaled (the first ones: it
        journals them in the order sent); the others are sent again, in order, on a new stream."""
        from websockets.exceptions import ConnectionClosed

        ws, self._ws = self._ws, None
        if ws is not None:
            ws.close()
        closed = error.rcvd if isinstance(error, ConnectionClosed) else None
        if closed is not None and closed.code not in CLOSE_AWAY:  # its refusal for good (a token, a session, a bug)
            raise StreamError(f"the server closed the ingest stream: {closed.code} {closed.reason}".rstrip())
        self.station.wait_until_back(error)
        arrived = _received(self.station, self.session) - self.base - self.held
        for _ in range(min(max(arrived, 0), len(self._in_flight))):
            self._in_flight.popleft()
            self.held += 1
            self.progress.step(accepted=True)
        waiting = sorted([*self._in_flight, *self._refused, *self._to_send], key=lambda item: item.index)
        self._in_flight.clear()
        self._refused.clear()
        self._to_send = deque(waiting)
        self._queued = 0


def _sensor(frame: DepthFrame, *, no_poses: bool) -> dict[str, Any]:
    """What the server needs beside the ImgFrame: the sensor's noise model and the pose (unless ``no_poses``; 16
    numbers, row-major camera-to-world)."""
    noise = frame.noise
    if noise.kind not in ("stereo", "structured_light", "laser"):
        raise ValueError(f"the server takes stereo, structured_light or laser frames, not {noise.kind}")
    fields: dict[str, Any] = {"sensor": noise.kind}
    if noise.kind == "stereo":
        fields["baseline_m"], fields["sigma_disparity_px"] = noise.baseline_m, noise.sigma_disparity_px  # type: ignore[attr-defined]
    elif noise.kind == "laser":
        fields["sigma_m"] = noise.sigma_axial_m  # type: ignore[attr-defined]
    if frame.pose is not None and not no_poses:
        fields["pose"] = [float(v) for v in frame.pose.ravel()]
    return fields


def _query(frame: DepthFrame, *, no_poses: bool) -> str:
    """The POST route's query (``_sensor``); the ImgFrame carries its own seq and timestamp."""
    fields = _sensor(frame, no_poses=no_poses)
    if "pose" in fields:
        fields["pose"] = ",".join(f"{v:.17g}" for v in fields["pose"])
    return urllib.parse.urlencode(fields)


def _header(frame: DepthFrame, *, no_poses: bool) -> dict[str, Any]:
    """The ingest stream's header of an ImgFrame message (the POST route's query as JSON, ``_sensor``)."""
    return {"content_type": PROTOBUF, **_sensor(frame, no_poses=no_poses)}


def _retry_after(headers: Any) -> float:
    try:
        return min(max(float(headers.get("Retry-After", 1)), 0.05), 30.0)
    except (TypeError, ValueError):
        return 1.0


def _detail(data: Any) -> str:
    if isinstance(data, dict) and "detail" in data:
        return str(data["detail"])
    return "" if data is None else str(data)
