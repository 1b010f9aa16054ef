"""``scanfuse stream``: a scanning station's client. It reads any source (a connected OAK, a recording, a dataset
folder) and pushes its frames into a session of a ``scanfuse serve`` as DepthAI ImgFrame messages, one
``POST /sessions/{id}/frames`` at a time on one kept-alive connection:

- back-pressure: a 429 or 503 is waited out for its Retry-After, then the same frame is sent again;
- a server that goes away (restart, crash) is waited for up to ``--reconnect-timeout``; then the session's
  ``frames_received`` (every frame the server journaled, acknowledged or not) says whether the frame in flight
  arrived, so no frame is sent twice and none is skipped;
- its rate and the push -> acknowledgement latency are on the progress line and in the last line.
"""

from __future__ import annotations

import argparse
import http.client
import itertools
import json
import os
import sys
import time
import urllib.parse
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
                    away_since = self._wait(away_since, exc)
                    continue
                self._wait_until_back(exc)
                return None, None
            if away_since is not None:
                self.reconnects += 1
            if status in (429, 503):
                time.sleep(_retry_after(headers))
                continue
            return status, data

    def _wait(self, away_since: float | None, error: Exception) -> float:
        now = time.monotonic()
        away_since = now if away_since is None else away_since
        if now - away_since > self.reconnect_timeout_s:
            raise StreamError(f"{self.server} has not answered for {self.reconnect_timeout_s:g} s ({error})")
        time.sleep(RETRY_S)
        return away_since

    def _wait_until_back(self, error: Exception) -> None:
        away_since: float | None = None
        while True:
            try:
                if self.request("GET", "/health")[0] == 200:
                    self.reconnects += 1
                    return
            except (OSError, http.client.HTTPException) as exc:
                error = exc
            away_since = self._wait(away_since, error)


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
        if args.frames is not None:
            total = min(total, args.frames) if total is not None else args.frames
        session, base = _session(station, args)
        sys.stdout.write(f"{NAME}: session {session} on {args.server}\n")
        sys.stdout.flush()
        start = time.perf_counter()
        with Progress(NAME, total=total) as progress:
            sent = _push_all(station, session, base, itertools.islice(frames, args.frames), no_poses=args.no_poses,
                             progress=progress)  # fmt: skip
    except (IngestError, StreamError, ValueError) as exc:
        return fail(NAME, str(exc))
    seconds = time.perf_counter() - start
    latencies = sorted(station.latencies)
    p50 = latencies[len(latencies) // 2] if latencies else 0.0
    p99 = latencies[min(len(latencies) - 1, int(0.99 * len(latencies)))] if latencies else 0.0
    sys.stdout.write(
        f"done: {sent} frames acknowledged in {seconds:.1f} s ({sent / max(seconds, 1e-9):.1f} frames/s), push -> "
        f"acknowledged p50 {p50 * 1000:.0f} ms, p99 {p99 * 1000:.0f} ms, {station.reconnects} reconnects\n"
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


def _query(frame: DepthFrame, *, no_poses: bool) -> str:
    """The push's query: the pose (unless ``no_poses``) and the sensor's noise model."""
    noise = frame.noise
    if noise.kind not in ("stereo", "structured_light", "laser"):
        raise ValueError(f"the server takes stereo, structured_light or laser frames, not {noise.kind}")
    query: dict[str, Any] = {"sensor": noise.kind}
    if noise.kind == "stereo":
        query["baseline_m"], query["sigma_disparity_px"] = noise.baseline_m, noise.sigma_disparity_px  # type: ignore[attr-defined]
    elif noise.kind == "laser":
        query["sigma_m"] = noise.sigma_axial_m  # type: ignore[attr-defined]
    if frame.pose is not None and not no_poses:
        query["pose"] = ",".join(f"{v:.17g}" for v in frame.pose.ravel())
    return urllib.parse.urlencode(query)


def _retry_after(headers: Any) -> float:
    try:
        return min(max(float(headers.get("Retry-After", 1)), 0.05), 30.0)
    except (TypeError, ValueError):
        return 1.0


def _detail(data: Any) -> str:
    if isinstance(data, dict) and "detail" in data:
        return str(data["detail"])
    return "" if data is None else str(data)
