"""Load: 4 stations pushing 640x480 frames at 30 fps each plus 20 WebSocket viewers against one real server.

Full run 5 minutes, reduced run (in `make test`) 1 minute. Measured: frames offered, acknowledged (202) and
refused (429/503, each with Retry-After), acknowledged frames lost (must be 0: every 202 ends up fused),
the server's peak RSS and its growth over the second half of the run (bounded: the queues are), the push ->
202 latency and the push -> fused latency (from the viewers' frame messages), p50 and p99.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from tests.utils.reliability import FULL, Report, sized
from tests.utils.server import ALPHA, BETA, call, frame_query, png16, server_process

STATIONS = 4
VIEWERS = 20
FPS = 30.0
SECONDS = sized(300, 60)
GAMMA, DELTA = "gamma-token-0003", "delta-token-0004"
TOKENS = (ALPHA, BETA, GAMMA, DELTA)
pytestmark = pytest.mark.timeout(SECONDS + 400)


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


class Station(threading.Thread):
    """Pushes the recording's frames (cycled, poses kept) at FPS to its own session, up to IN_FLIGHT requests at a
    time as a camera's uploader would: a camera does not wait, so a refused frame is dropped, and a frame whose
    turn comes while every upload slot is busy is counted as not sent."""

    IN_FLIGHT = 16  # more than the server queue (8 a session), so that the server, not the client, decides

    def __init__(self, base: str, token: str, session: str, frames: list[tuple[bytes, str]], stop: threading.Event):
        super().__init__(daemon=True)
        self.base, self.token, self.session, self.frames, self.stop = base, token, session, frames, stop
        self.offered = self.not_sent = self.acknowledged = self.refused = self.refused_without_retry_after = 0
        self.other: dict[int, int] = {}
        self.ack_latency: list[float] = []
        self.refusal_latency: list[float] = []
        self._lock = threading.Lock()
        self._slots = threading.Semaphore(self.IN_FLIGHT)
        self._uploads: list[threading.Thread] = []

    def run(self) -> None:
        start = time.monotonic()
        for seq in itertools.count():
            if self.stop.is_set():
                break
            self.offered += 1
            if self._slots.acquire(blocking=False):
                upload = threading.Thread(target=self._upload, args=(seq,), daemon=True)
                upload.start()
                self._uploads.append(upload)
            else:
                self.not_sent += 1
            delay = start + (seq + 1) / FPS - time.monotonic()
            if delay > 0:
                self.stop.wait(delay)
        for upload in self._uploads:
            upload.join(timeout=90)

    def _upload(self, seq: int) -> None:
        try:
            body, query = self.frames[seq % len(self.frames)]
            url = f"{self.base}/sessions/{self.session}/frames?{query}&seq={seq}"
            request = urllib.request.Request(
                url, data=body, method="POST",
                headers={"Authorization": f"Bearer {self.token}", "Content-Type": "image/png"},
            )  # fmt: skip
            sent = time.monotonic()
            try:
                with urllib.request.urlopen(request, timeout=60) as response:
                    response.read()
                    status, headers = response.status, response.headers
            except urllib.error.HTTPError as error:
                error.read()
                status, headers = error.code, error.headers
            with self._lock:
                if status == 202:
                    self.acknowledged += 1
                    self.ack_latency.append(time.monotonic() - sent)
                elif status in (429, 503):
                    self.refused += 1
                    self.refusal_latency.append(time.monotonic() - sent)
                    self.refused_without_retry_after += headers.get("Retry-After") is None
                else:
                    self.other[status] = self.other.get(status, 0) + 1
        finally:
            self._slots.release()


class Viewer(threading.Thread):
    """A live client of one session (no acks: it reads as fast as it can)."""

    def __init__(self, base: str, token: str, session: str, stop: threading.Event):
        super().__init__(daemon=True)
        self.url = f"ws{base[4:]}/sessions/{session}/live?regions=0"
        self.token, self.stop = token, stop
        self.messages = 0
        self.latency: list[float] = []
        self.error: str | None = None

    def run(self) -> None:
        try:
            with connect(self.url, additional_headers={"Authorization": f"Bearer {self.token}"}) as socket:
                while not self.stop.is_set():
                    try:
                        message = json.loads(socket.recv(timeout=1.0))
                    except TimeoutError:
                        continue
                    self.messages += 1
                    if message["type"] == "frame" and message["accepted"]:
                        self.latency.append(float(message["latency_s"]))
        except Exception as exc:  # a viewer dropped by the server is a failure the test reports
            self.error = f"{type(exc).__name__}: {exc}"


def encoded_frames() -> list[tuple[bytes, str]]:
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    return [(png16(f.depth), frame_query(f).split("&timestamp=")[0]) for f in frames]


def test_four_stations_at_30_fps_and_20_viewers_lose_no_acknowledged_frame(tmp_path: Path, report: Report) -> None:
    env = {
        "SCANFUSE_TOKENS": ",".join(f"s{i}={token}" for i, token in enumerate(TOKENS)),
        "SCANFUSE_DATA_DIR": str(tmp_path / "data"),
    }
    frames = encoded_frames()
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (process, base):
        sessions = []
        for token in TOKENS:
            status, created = call("POST", f"{base}/sessions", token=token, body={"source": {"kind": "push"}})
            assert status == 201, created
            sessions.append(created["id"])
        stop = threading.Event()
        viewers = [Viewer(base, TOKENS[i % STATIONS], sessions[i % STATIONS], stop) for i in range(VIEWERS)]
        stations = [Station(base, TOKENS[i], sessions[i], frames, stop) for i in range(STATIONS)]
        memory: list[tuple[float, int]] = []
        for thread in [*viewers, *stations]:
            thread.start()
        started = time.monotonic()
        while time.monotonic() - started < SECONDS:
            memory.append((time.monotonic() - started, rss_bytes(process.pid)))
            time.sleep(0.5)
        stop.set()
        for station in stations:
            station.join(timeout=90)
        # every acknowledged frame must end up fused: wait for the queues to drain
        deadline = time.monotonic() + 120
        while True:
            infos = [call("GET", f"{base}/sessions/{s}", token=t)[1] for s, t in zip(sessions, TOKENS, strict=True)]
            done = [i["frames_integrated"] + i["frames_rejected"] for i in infos]
            if all(d == st.acknowledged for d, st in zip(done, stations, strict=True)) or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        for viewer in viewers:
            viewer.join(timeout=10)
        peak = max(rss for _, rss in memory)
        peak_hwm = peak
        for line in Path(f"/proc/{process.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                peak_hwm = int(line.split()[1]) * 1024

    offered = sum(s.offered for s in stations)
    acknowledged = sum(s.acknowledged for s in stations)
    refused = sum(s.refused for s in stations)
    lost = sum(
        st.acknowledged - i["frames_integrated"] - i["frames_rejected"] for st, i in zip(stations, infos, strict=True)
    )
    fusion_rejected = sum(i["frames_rejected"] for i in infos)
    ack_latency = np.concatenate([s.ack_latency for s in stations]) * 1000
    fused_latency = np.concatenate([v.latency for v in viewers]) * 1000
    refusal_latency = np.concatenate([[0.0], *[s.refusal_latency for s in stations]]) * 1000
    half = [rss for t, rss in memory if t >= SECONDS / 2]
    growth = (max(half) - half[0]) / 2**20
    other: dict[int, int] = {}
    for station in stations:
        for code, n in station.other.items():
            other[code] = other.get(code, 0) + n
    report.add(
        "load",
        f"{STATIONS} stations x 640x480 PNG at {FPS:.0f} fps + {VIEWERS} WebSocket viewers, loopback",
        amount=f"{SECONDS} s, {offered} frames offered",
        result=(
            f"{sum(s.not_sent for s in stations)} not sent (all {Station.IN_FLIGHT} upload slots busy), "
            f"{acknowledged} acknowledged ({acknowledged / SECONDS:.1f}/s), {refused} refused with 429 + Retry-After "
            f"({100 * refused / max(offered, 1):.0f} %, answered in p50 {np.percentile(refusal_latency, 50):.0f} ms), "
            f"{fusion_rejected} rejected by fusion; push -> 202 p50 "
            f"{np.percentile(ack_latency, 50):.0f} ms p99 {np.percentile(ack_latency, 99):.0f} ms; push -> fused p50 "
            f"{np.percentile(fused_latency, 50):.0f} ms p99 {np.percentile(fused_latency, 99):.0f} ms; peak RSS "
            f"{peak_hwm / 2**20:.0f} MiB (+{growth:.0f} MiB over the second half); viewers dropped: "
            f"{sum(v.error is not None for v in viewers)} of {VIEWERS}"
        ),
        lost=f"{lost} acknowledged frames",
    )
    assert lost == 0, [(st.acknowledged, i) for st, i in zip(stations, infos, strict=True)]
    assert not other, f"answers other than 202/429/503: {other}"
    assert acknowledged > 0 and all(s.acknowledged > 0 for s in stations)  # every station gets through
    assert sum(s.refused_without_retry_after for s in stations) == 0  # refusals say when to come back
    assert [v.error for v in viewers] == [None] * VIEWERS and all(v.messages > 0 for v in viewers)
    assert peak_hwm < 4 * 2**30  # bounded: the queues hold at most queue_size frames a session
    assert growth < (400 if FULL else 600), f"RSS grew {growth:.0f} MiB over the second half"
