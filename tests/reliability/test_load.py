"""Load: 4 stations pushing 640x480 frames at 30 fps each plus 20 WebSocket viewers against one real server.

Full run 5 minutes, reduced run (in `make test`) 1 minute. Each station pushes the shipped recording's 45
frames over and over at new places: the run is cut into 2 x PLACEMENTS spans; a frame offered in span j is posed
at its recorded pose moved PLACEMENT_STEP_M * (j mod PLACEMENTS) along x (several scene sizes). In the first half
every span puts the scene where nothing is yet, so the cloud grows by a copy of the scene a span; the second half
visits those places again, so the cloud grows only by the frames each place had not fused yet. Sending every
cycle to new space for the whole run would hold ~50-70 k new cells a fused frame (~30 M a station in the full
run: more than the machine has), and would leave no phase in which a leak and a growing cloud can be told apart.
Measured:

- frames offered, acknowledged (202) and refused (429/503, each with Retry-After);
- lost frames, by sequence number: every push carries its own ``seq``; a station keeps the seqs answered 202,
  the server's journal (frames.jsonl, the data dir is the test's) lists the seqs it journaled in order, and the
  session status says how many were fused. No route lists fused seqs (the live socket merges frame messages
  for a slow reader, so it names only some), but fusion takes frames in journal order (one worker, one FIFO
  queue filled under the journal's lock), so the fused seqs are the journal's first ``frames_integrated +
  frames_rejected``; every seq a viewer saw fused must be among them. Lost = acknowledged seqs not fused: none;
- the cloud's growth: cells at the end of the first span and at the end (the status), at least 1.5x;
- memory as a series: the server's RSS and the cells (from the viewers' messages) at 10/25/50/75/100 % of the
  run, the RSS slope over the second half (MiB/min), and bytes per cell: above the idle server's RSS at 50 % and
  at the end, and growth over growth in each half. Plateau criterion: the first half's growth (10-50 %, past
  the warm-up) measures what a cell costs, fixed costs that still grow included; the second half's RSS growth
  must be explained by its cell growth at that cost, within 50 % + 192 MiB. Memory that grows with frames or
  time instead of cells (frames, snapshots or messages kept) fails it: a 2 MB-a-frame leak is several hundred
  MiB over the second half of the reduced run;
- the push -> 202 latency and the push -> fused latency (from the viewers' frame messages), p50 and p99.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from tests.utils.reliability import Report, sized
from tests.utils.server import ALPHA, BETA, call, png16, server_process

STATIONS = 4
VIEWERS = 20
FPS = 30.0
SECONDS = sized(300, 60)
PLACEMENTS = 4  # places of the scene, a new one every span of the first half, visited again in the second
PLACEMENT_STEP_M = 20.0  # the recorded scene is ~5 m across
VOXEL_SIZE_M = 0.02  # a copy of the scene is ~190 k cells (760 k at the default 1 cm): the full run's cloud fits
FRACTIONS = (0.1, 0.25, 0.5, 0.75, 1.0)
GAMMA, DELTA = "gamma-token-0003", "delta-token-0004"
TOKENS = (ALPHA, BETA, GAMMA, DELTA)
MIB = 2**20
pytestmark = pytest.mark.timeout(SECONDS + 400)


def rss_bytes(pid: int, field_name: str = "VmRSS") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field_name}:"):
            return int(line.split()[1]) * 1024
    return 0


@dataclass(frozen=True)
class RecordedFrame:
    """One frame of the recording as a station sends it: the PNG, its intrinsics query and its recorded pose."""

    png: bytes
    intrinsics: str
    pose: np.ndarray  # (4, 4) camera to world


def placed_pose(frame: RecordedFrame, seq: int) -> str:
    """The pose query value of ``frame`` offered as ``seq``: its recorded pose moved to its span's place."""
    placement = int(seq * 2 * PLACEMENTS // (SECONDS * FPS)) % PLACEMENTS
    offset = np.eye(4)
    offset[0, 3] = PLACEMENT_STEP_M * placement
    return ",".join(f"{v:.9g}" for v in (offset @ frame.pose).ravel())


class Station(threading.Thread):
    """Pushes the recording's frames (cycled, each at its span's place, seq = the offer's number) at FPS to its
    own session, up to IN_FLIGHT requests at a
    time as a camera's uploader would: a camera does not wait, so a refused frame is dropped, and a frame whose
    turn comes while every upload slot is busy is counted as not sent."""

    IN_FLIGHT = 16  # more than the server queue (8 a session), so that the server, not the client, decides

    def __init__(self, base: str, token: str, session: str, frames: list[RecordedFrame], stop: threading.Event):
        super().__init__(daemon=True)
        self.base, self.token, self.session, self.frames, self.stop = base, token, session, frames, stop
        self.offered = self.not_sent = self.acknowledged = self.refused = self.refused_without_retry_after = 0
        self.other: dict[int | str, int] = {}
        self.acknowledged_seqs: set[int] = set()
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
            frame = self.frames[seq % len(self.frames)]
            query = f"{frame.intrinsics}&pose={placed_pose(frame, seq)}&seq={seq}"
            request = urllib.request.Request(
                f"{self.base}/sessions/{self.session}/frames?{query}", data=frame.png, method="POST",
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
            except OSError as error:  # no answer (a timeout, a reset): neither acknowledged nor refused
                with self._lock:
                    self.other[type(error).__name__] = self.other.get(type(error).__name__, 0) + 1
                return
            with self._lock:
                if status == 202:
                    self.acknowledged += 1
                    self.acknowledged_seqs.add(seq)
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
        self.fused_seqs: set[int] = set()
        self.cells: list[tuple[float, int]] = []  # (monotonic time, the session's cells)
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
                    if message["type"] == "frame":
                        self.fused_seqs.add(int(message["seq"]))
                        if message["accepted"]:
                            self.latency.append(float(message["latency_s"]))
                    if message["type"] in ("frame", "stats") and message.get("cells") is not None:
                        self.cells.append((time.monotonic(), int(message["cells"])))
        except Exception as exc:  # a viewer dropped by the server is a failure the test reports
            self.error = f"{type(exc).__name__}: {exc}"


def encoded_frames() -> list[RecordedFrame]:
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    return [
        RecordedFrame(
            png16(f.depth), f"fx={f.K[0, 0]}&fy={f.K[1, 1]}&cx={f.K[0, 2]}&cy={f.K[1, 2]}&depth_scale=1000", f.pose
        )
        for f in frames
    ]


def journaled_seqs(data_dir: Path, session: str) -> list[int]:
    """The seqs of the session's journal (frames.jsonl), in the order they were journaled (and queued)."""
    lines = (data_dir / "sessions" / session / "frames.jsonl").read_text().splitlines()
    return [int(json.loads(line)["seq"]) for line in lines if line.strip()]


def latest_at(series: list[tuple[float, int]], when: float) -> int:
    """The last value of a (time, value) series at or before ``when`` (0 before the first)."""
    earlier = [value for t, value in series if t <= when]
    return earlier[-1] if earlier else 0


@dataclass(frozen=True)
class MemorySeries:
    """The server's RSS and the fused cells (all sessions) over the run, read at FRACTIONS of it."""

    idle: int  # RSS before the stations start, bytes
    times: list[float]  # seconds since the start
    rss: list[int]  # bytes
    cells: list[int]

    def slope_mib_per_min(self) -> float:
        """Least-squares RSS slope over the second half of the run."""
        t = np.array(self.times)
        half = t >= t[-1] / 2
        return float(np.polyfit(t[half] / 60, np.array(self.rss)[half] / MIB, 1)[0])

    def at(self, fraction: float) -> tuple[int, int]:
        """(RSS, cells) at the last sample at or before ``fraction`` of the run."""
        index = max(i for i, t in enumerate(self.times) if t <= fraction * self.times[-1] + 1e-9)
        return self.rss[index], self.cells[index]

    def bytes_per_cell(self, fraction: float) -> float:
        rss, cells = self.at(fraction)
        return (rss - self.idle) / max(cells, 1)

    def marginal_bytes_per_cell(self, start: float, end: float) -> float:
        """RSS growth over cell growth between two fractions of the run."""
        (rss0, cells0), (rss1, cells1) = self.at(start), self.at(end)
        return (rss1 - rss0) / max(cells1 - cells0, 1)

    def summary(self) -> str:
        points = ", ".join(
            f"{100 * f:.0f} % {self.at(f)[0] / MIB:.0f} MiB / {self.at(f)[1] / 1e6:.2f} M cells" for f in FRACTIONS
        )
        return (
            f"RSS idle {self.idle / MIB:.0f} MiB, then {points}; second half {self.slope_mib_per_min():+.0f} MiB/min; "
            f"above idle {self.bytes_per_cell(0.5):.0f} B/cell at 50 %, "
            f"{self.bytes_per_cell(1.0):.0f} B/cell at the end (growth over growth: "
            f"{self.marginal_bytes_per_cell(0.1, 0.5):.0f} B/cell 10-50 %, "
            f"{self.marginal_bytes_per_cell(0.5, 1.0):.0f} B/cell 50-100 %)"
        )


def test_four_stations_at_30_fps_and_20_viewers_lose_no_acknowledged_frame(tmp_path: Path, report: Report) -> None:
    """No acknowledged seq goes unfused, the cloud grows (end >= 1.5 x the first span's cells), and memory
    plateaus: the second half's RSS growth is explained by its cell growth at the bytes per cell the first half's
    growth measured (10-50 % of the run), within 50 % + 192 MiB (see the module's docstring for why)."""
    data_dir = tmp_path / "data"
    env = {
        "SCANFUSE_TOKENS": ",".join(f"s{i}={token}" for i, token in enumerate(TOKENS)),
        "SCANFUSE_DATA_DIR": str(data_dir),
    }
    frames = encoded_frames()
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (process, base):
        sessions = []
        for token in TOKENS:
            status, created = call(
                "POST", f"{base}/sessions", token=token, body={"source": {"kind": "push"}, "voxel_size_m": VOXEL_SIZE_M}
            )
            assert status == 201, created
            sessions.append(created["id"])
        stop = threading.Event()
        viewers = [Viewer(base, TOKENS[i % STATIONS], sessions[i % STATIONS], stop) for i in range(VIEWERS)]
        stations = [Station(base, TOKENS[i], sessions[i], frames, stop) for i in range(STATIONS)]
        idle = rss_bytes(process.pid)
        memory: list[tuple[float, int]] = []
        for thread in [*viewers, *stations]:
            thread.start()
        started = time.monotonic()
        while time.monotonic() - started < SECONDS:
            memory.append((time.monotonic(), rss_bytes(process.pid)))
            time.sleep(0.5)
        memory.append((time.monotonic(), rss_bytes(process.pid)))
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
        peak_hwm = rss_bytes(process.pid, "VmHWM")
        journals = [journaled_seqs(data_dir, s) for s in sessions]

    # lost frames, by seq: acknowledged, but not among the fused (the journal's first `done`)
    fused = [set(journal[:count]) for journal, count in zip(journals, done, strict=True)]
    lost = sorted((i, seq) for i, st in enumerate(stations) for seq in st.acknowledged_seqs - fused[i])
    unacknowledged_journaled = sum(len(set(j) - st.acknowledged_seqs) for j, st in zip(journals, stations, strict=True))
    seen_not_fused = [
        seq for i, v in enumerate(viewers) for seq in v.fused_seqs - fused[i % STATIONS]
    ]  # a viewer saw a seq fused that the journal order does not put among the fused
    # the cloud over the run: each session's cells from its viewers' messages (cells only grow)
    cell_series = [sorted(itertools.chain(*(v.cells for v in viewers[i::STATIONS]))) for i in range(STATIONS)]
    series = MemorySeries(
        idle=idle,
        times=[t - started for t, _ in memory],
        rss=[rss for _, rss in memory],
        cells=[sum(latest_at(cells, t) for cells in cell_series) for t, _ in memory],
    )
    first_span_cells = sum(latest_at(cells, started + SECONDS / (2 * PLACEMENTS)) for cells in cell_series)
    end_cells = sum(int(i["cells"]) for i in infos)
    (middle_rss, middle_cells), (end_rss, last_cells) = series.at(0.5), series.at(1.0)
    second_half_growth = end_rss - middle_rss
    explained = 1.5 * series.marginal_bytes_per_cell(0.1, 0.5) * (last_cells - middle_cells) + 192 * MIB

    offered = sum(s.offered for s in stations)
    acknowledged = sum(s.acknowledged for s in stations)
    refused = sum(s.refused for s in stations)
    fusion_rejected = sum(i["frames_rejected"] for i in infos)
    ack_latency = np.concatenate([s.ack_latency for s in stations]) * 1000
    fused_latency = np.concatenate([v.latency for v in viewers]) * 1000
    refusal_latency = np.concatenate([[0.0], *[s.refusal_latency for s in stations]]) * 1000
    other: dict[int | str, int] = {}
    for station in stations:
        for code, n in station.other.items():
            other[code] = other.get(code, 0) + n
    report.add(
        "load",
        f"{STATIONS} stations x 640x480 PNG at {FPS:.0f} fps + {VIEWERS} WebSocket viewers, loopback; the recording "
        f"moved {PLACEMENT_STEP_M:.0f} m every {SECONDS / (2 * PLACEMENTS):.1f} s to {PLACEMENTS} places, visited "
        f"again in the second half ({VOXEL_SIZE_M * 100:.0f} cm cells)",
        amount=f"{SECONDS} s, {offered} frames offered",
        result=(
            f"{sum(s.not_sent for s in stations)} not sent (all {Station.IN_FLIGHT} upload slots busy), "
            f"{acknowledged} acknowledged ({acknowledged / SECONDS:.1f}/s), {refused} refused with 429 + Retry-After "
            f"({100 * refused / max(offered, 1):.0f} %, answered in p50 {np.percentile(refusal_latency, 50):.0f} ms), "
            f"{fusion_rejected} rejected by fusion; push -> 202 p50 "
            f"{np.percentile(ack_latency, 50):.0f} ms p99 {np.percentile(ack_latency, 99):.0f} ms; push -> fused p50 "
            f"{np.percentile(fused_latency, 50):.0f} ms p99 {np.percentile(fused_latency, 99):.0f} ms; cloud "
            f"{first_span_cells / 1e6:.2f} M cells after the first span, {end_cells / 1e6:.2f} M at the end "
            f"({end_cells / max(first_span_cells, 1):.1f}x); memory: {series.summary()}; second half's growth within "
            f"its cells at the first half's cost + 50 % + 192 MiB ({second_half_growth / MIB:.0f} <= "
            f"{explained / MIB:.0f} MiB), peak "
            f"{peak_hwm / MIB:.0f} MiB; viewers dropped: {sum(v.error is not None for v in viewers)} of {VIEWERS}"
        ),
        lost=f"{len(lost)} acknowledged frames (by seq: acknowledged, not fused)"
        + (f", first {lost[:5]} (station, seq)" if lost else ""),
    )
    assert not lost, (lost[:20], [(st.acknowledged, i) for st, i in zip(stations, infos, strict=True)])
    assert unacknowledged_journaled <= sum(other.values()), "journaled seqs no push was told about"
    assert not seen_not_fused, f"viewers saw seqs fused beyond the journal's first {done}: {seen_not_fused[:10]}"
    assert not other, f"answers other than 202/429/503: {other}"
    assert acknowledged > 0 and all(s.acknowledged > 0 for s in stations)  # every station gets through
    assert sum(s.refused_without_retry_after for s in stations) == 0  # refusals say when to come back
    assert [v.error for v in viewers] == [None] * VIEWERS and all(v.messages > 0 for v in viewers)
    assert end_cells >= 1.5 * first_span_cells > 0, (first_span_cells, end_cells)  # the cloud grows
    assert second_half_growth <= explained, series.summary()  # memory follows the cloud, not the frames
    assert peak_hwm < 8 * 2**30
