"""The live WebSocket and /metrics against a real `scanfuse serve` on a loopback port, with real frames."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.live import LiveHubs, LiveOptions, stream
from service.live.hub import BEST_VIEW_MOVE_M, BEST_VIEW_TURN_DEG
from service.sessions import SessionManager
from service.sessions.limits import SessionLimits
from tests.utils.server import ALPHA, BETA, call, frame_query, png16, running_server

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    folder = tmp_path_factory.mktemp("live")
    env = {
        "SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}",
        "SCANFUSE_SERVER__QUEUE_SIZE": "32",
        "SCANFUSE_DATA_DIR": str(folder / "data"),
    }
    with running_server(folder / "serve.log", env, "--no-default-session") as base:
        yield base


@pytest.fixture(scope="module")
def frames() -> list[Any]:
    return list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:16]


def new_session(server: str) -> str:
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    assert status == 201, created
    return str(created["id"])


def push(server: str, session: str, frame: Any) -> None:
    url = f"{server}/sessions/{session}/frames?{frame_query(frame)}"
    status, answer = call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")
    assert status == 202, answer


def wait_fused(server: str, session: str, count: int) -> dict[str, Any]:
    deadline = time.monotonic() + 60
    while True:
        info: dict[str, Any] = call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]
        if info["frames_integrated"] + info["frames_rejected"] >= count:
            return info
        assert time.monotonic() < deadline, info
        time.sleep(0.05)


def live(server: str, session: str, *, token: str | None = ALPHA, query: str = "") -> ClientConnection:
    url = server.replace("http://", "ws://") + f"/sessions/{session}/live" + (f"?{query}" if query else "")
    headers = {"Authorization": f"Bearer {token}"} if token else None
    return connect(url, additional_headers=headers, proxy=None, open_timeout=10)


def receive(ws: ClientConnection, timeout: float = 10.0) -> dict[str, Any]:
    message: dict[str, Any] = json.loads(ws.recv(timeout=timeout))
    return message


def close_code(ws: ClientConnection) -> tuple[int, str]:
    with pytest.raises(ConnectionClosed) as closed:
        ws.recv(timeout=10)
    assert closed.value.rcvd is not None
    return closed.value.rcvd.code, closed.value.rcvd.reason


def axis(view: dict[str, Any]) -> np.ndarray:
    """The viewing direction (camera z) of a next view's row-major pose."""
    return np.array(view["pose"]).reshape(4, 4)[:3, 2]


def refused(server: str, session: str, *, token: str | None = ALPHA, query: str = "") -> tuple[int, str]:
    with live(server, session, token=token, query=query) as ws:
        return close_code(ws)


def test_one_frame_message_per_fused_frame_regions_metrics_and_end(server: str, frames: list[Any]) -> None:
    session = new_session(server)
    with live(server, session) as ws:
        hello = receive(ws)
        assert hello["type"] == "hello" and hello["session"] == session and hello["frames_integrated"] == 0
        for i, frame in enumerate(frames[:5]):  # one at a time: each fused before the next is pushed
            push(server, session, frame)
            wait_fused(server, session, i + 1)
        messages = [receive(ws)]
        while not (messages[-1]["type"] == "stats" and messages[-1]["frames_integrated"] == 5):
            messages.append(receive(ws))
        with pytest.raises(TimeoutError):  # the last regions within their interval, then silence
            while True:
                messages.append(receive(ws, timeout=2.5))
                assert messages[-1]["type"] != "frame", messages[-1]  # no duplicates

        frame_messages = [m for m in messages if m["type"] == "frame"]
        assert [m["seq"] for m in frame_messages] == [f.seq for f in frames[:5]]
        assert [m["frames_integrated"] for m in frame_messages] == [1, 2, 3, 4, 5]
        assert all(m["accepted"] and m["frames_rejected"] == 0 and m["latency_s"] > 0 for m in frame_messages)
        assert all(m["points"] > 0 and m["queue_depth"] >= 0 and m["tracking"] is None for m in frame_messages)
        stats = [m for m in messages if m["type"] == "stats"]
        assert stats[-1]["frames_integrated"] == 5 and 0 < stats[-1]["mean_confidence"] < 1
        assert 0 <= stats[-1]["coverage"] <= 1 and stats[-1]["cells"] > 10_000
        # once frames stopped, the statistics are told once more, up to date: what a REST read says
        info = call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]
        assert stats[-1]["stale_frames"] == 0 and info["stale_frames"] == 0
        assert stats[-1]["mean_confidence"] == pytest.approx(info["mean_confidence"], abs=1e-6)
        regions = [m for m in messages if m["type"] == "regions"]
        assert regions[0]["new"] and not regions[0]["resolved"]
        assert all(0 < len(m["new"]) + len(m["changed"]) + len(m["resolved"]) for m in regions)
        told = set()  # diffs add up to the server's current best regions, by stable id
        for m in regions:
            assert not {r["id"] for r in m["new"]} & told and {r["id"] for r in m["changed"]} <= told
            told = (told | {r["id"] for r in m["new"]}) - set(m["resolved"])
        assert len(told) <= 50
        current = call("GET", f"{server}/sessions/{session}/regions?limit=50", token=ALPHA)[1]
        assert told == {r["id"] for r in current}
        # the best next view, told when it changes: the last one told is the server's current best (within the
        # change it takes to be told again), each told one moved or turned beyond that from the one before
        views = [m for m in messages if m["type"] == "next_view"]
        best = call("GET", f"{server}/sessions/{session}/next_views?k=1", token=ALPHA)[1]["views"][0]
        assert views and len(views[-1]["pose"]) == 16 and views[-1]["gain"] >= 0
        assert math.dist(views[-1]["position"], best["position"]) <= BEST_VIEW_MOVE_M + 1e-6
        for before, after in itertools.pairwise(views):
            turned = math.degrees(math.acos(min(1.0, float(np.dot(axis(before), axis(after))))))
            assert math.dist(before["position"], after["position"]) > BEST_VIEW_MOVE_M or turned > BEST_VIEW_TURN_DEG

        status, text = call("GET", f"{server}/metrics", token=ALPHA)
        assert status == 200
        samples = {
            (s.name, s.labels.get("session") or s.labels.get("state") or s.labels.get("le", "")): s.value
            for family in text_string_to_metric_families(text.decode())
            for s in family.samples
            if s.labels.get("station") == "alpha"
        }
        assert samples["scanfuse_frames_received_total", session] == 5
        assert samples["scanfuse_frames_integrated_total", session] == 5
        assert samples["scanfuse_frames_rejected_total", session] == 0
        assert samples["scanfuse_queue_depth", session] == 0
        assert samples["scanfuse_live_clients", session] == 1
        assert samples["scanfuse_sessions", "running"] >= 1
        latency_count = samples["scanfuse_frame_latency_seconds_count", ""]
        assert latency_count >= 5 and samples["scanfuse_frame_latency_seconds_sum", ""] > 0
        assert samples["scanfuse_frame_latency_seconds_bucket", "+Inf"] == latency_count
        assert samples["scanfuse_frame_latency_seconds_bucket", "0.005"] <= latency_count

        assert call("GET", f"{server}/metrics")[0] == 401
        status, other = call("GET", f"{server}/metrics", token=BETA)
        assert status == 200 and session not in other.decode()  # a station sees its own sessions only

        assert call("POST", f"{server}/sessions/{session}/stop", token=ALPHA)[0] == 200
        tail = [receive(ws)]
        while tail[-1]["type"] != "end":
            tail.append(receive(ws))
        assert tail[-1] == {"type": "end", "state": "stopped", "error": ""}
        assert close_code(ws)[0] == 1000

    with live(server, session) as late:  # a client joining later is told the current state, then the end
        joined = [receive(late)]
        while joined[-1]["type"] != "end":
            joined.append(receive(late))
        assert [m["type"] for m in joined] == ["hello", "stats", "regions", "next_view", "end"]
        assert joined[3]["frames_integrated"] == 5  # the current best view, computed afresh for the new client
        np.testing.assert_allclose(joined[3]["pose"], best["pose"], atol=1e-4)
        assert joined[0]["frames_integrated"] == 5 and joined[1] == stats[-1]
        assert {r["id"] for r in joined[2]["new"]} == told and not joined[2]["changed"] + joined[2]["resolved"]
        assert close_code(late)[0] == 1000


def test_tokens_sessions_and_parameters(server: str) -> None:
    session = new_session(server)
    assert refused(server, session, token=None) == (1008, "missing or unknown token")
    assert refused(server, session, token="not-a-token-at-all")[0] == 1008
    assert refused(server, session, token=BETA) == (4404, f"no session {session!r}")  # another station's
    assert refused(server, "nosuchsession")[0] == 4404
    code, reason = refused(server, session, query="regions=-1")
    assert code == 4422 and "regions" in reason
    assert refused(server, session, query="ack=maybe")[0] == 4422
    with live(server, session, token=None, query=f"token={ALPHA}") as ws:  # browsers: the token in the query
        assert receive(ws)["type"] == "hello"


def test_a_slow_client_gets_the_newest_state_not_a_backlog(server: str, frames: list[Any]) -> None:
    session = new_session(server)
    with live(server, session, query="ack=1&regions=0") as ws:
        assert receive(ws)["ack"] is True
        push(server, session, frames[0])
        while (first := receive(ws))["type"] != "frame":  # statistics may come first
            ws.send("ack")
        assert first["frames_integrated"] == 1  # and now the client stops reading and acknowledging
        for frame in frames[1:]:  # the client reads nothing meanwhile
            push(server, session, frame)
        wait_fused(server, session, len(frames))
        time.sleep(1.5)  # statistics catch up too
        latest = call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]
        with pytest.raises(TimeoutError):
            ws.recv(timeout=0.3)  # nothing is sent before the client acknowledges
        ws.send("ack")
        newest = receive(ws)
        assert newest["type"] == "frame" and newest["seq"] == frames[-1].seq
        assert newest["frames_integrated"] == latest["frames_integrated"] == len(frames)
        assert newest["cells"] == latest["cells"]  # statistics of the last frame, merged in
        with pytest.raises(TimeoutError):  # nothing older is left to send
            while True:
                ws.send("ack")
                assert receive(ws, timeout=1.0)["type"] != "frame"


class _BlockedSocket:
    """A WebSocket stand-in whose sends wait until released, like a client that does not read."""

    def __init__(self) -> None:
        self.sent: list[dict[str, Any]] = []
        self.open = asyncio.Event()
        self.open.set()
        self.disconnect = asyncio.Event()

    async def send_text(self, text: str) -> None:
        await self.open.wait()
        self.sent.append(json.loads(text))

    async def receive(self) -> dict[str, Any]:
        await self.disconnect.wait()
        return {"type": "websocket.disconnect", "code": 1000}

    async def close(self, code: int = 1000, reason: str = "") -> None:
        self.disconnect.set()


def test_without_acks_a_blocked_send_is_followed_by_the_newest_frame_not_a_backlog() -> None:
    manager = SessionManager(queue_size=4, region_options={}, points_options={})
    session = manager.create(station="local", source={"kind": "push"}, voxel_size=0.01, fidelity=True)
    hubs = LiveHubs()

    def event(n: int) -> dict[str, Any]:
        return {
            "session": session.id, "seq": n, "accepted": False, "reason": "test", "latency_s": 0.01,
            "frames_integrated": 0, "frames_rejected": n, "points": 0, "queue_depth": 0,
        }  # fmt: skip

    async def scenario() -> list[dict[str, Any]]:
        socket = _BlockedSocket()
        task = asyncio.create_task(stream(socket, session, hubs, LiveOptions(regions_limit=0)))  # type: ignore[arg-type]
        while not socket.sent:
            await asyncio.sleep(0.01)
        socket.open.clear()  # the client stops reading
        for listener in list(session.listeners):
            listener(event(1))
        await asyncio.sleep(0.1)  # the frame-1 message is stuck in send
        for n in range(2, 50):
            for listener in list(session.listeners):
                listener(event(n))
        await asyncio.sleep(0.1)
        socket.open.set()
        await asyncio.sleep(0.2)
        socket.disconnect.set()
        await asyncio.wait_for(task, 5)
        return socket.sent

    try:
        sent = asyncio.run(scenario())
    finally:
        hubs.close()
        manager.close()
    frames = [m["seq"] for m in sent if m["type"] == "frame"]
    assert sent[0]["type"] == "hello" and frames[-1] == 49 and len(frames) <= 2  # 1 may have been stuck in send
    assert hubs.clients(session.id) == 0 and len(session.listeners) == 0


def test_browsers_send_the_token_in_a_subprotocol_not_the_url(server: str) -> None:
    import base64

    from websockets.typing import Subprotocol

    session = new_session(server)
    url = server.replace("http://", "ws://") + f"/sessions/{session}/live"

    def offered(token: str) -> list[Subprotocol]:
        encoded = base64.urlsafe_b64encode(token.encode()).decode().rstrip("=")
        return [Subprotocol("scanfuse"), Subprotocol(f"scanfuse.token.{encoded}")]

    with connect(url, subprotocols=offered(ALPHA), proxy=None, open_timeout=10) as ws:
        assert ws.subprotocol == "scanfuse"  # a browser fails the connection unless one it offered is chosen
        assert receive(ws)["type"] == "hello"
    for token, code in (("gamma-token-9999", 1008), ("gamma-✓-token", 1008), (BETA, 4404)):
        with connect(url, subprotocols=offered(token), proxy=None, open_timeout=10) as ws:
            assert close_code(ws)[0] == code, token
    bad = [Subprotocol("scanfuse"), Subprotocol("scanfuse.token.%%%")]
    with connect(url, subprotocols=bad, proxy=None, open_timeout=10) as ws:
        assert close_code(ws)[0] == 1008


def test_frames_without_poses_report_their_tracking_state_in_messages_status_and_metrics(
    server: str, frames: list[Any]
) -> None:
    session = new_session(server)
    far = next(f for f in open_source("recording", path=sample_path(DEFAULT_RECORDING)) if f.seq == 400)
    with live(server, session) as ws:
        hello = receive(ws)
        assert hello["type"] == "hello" and hello["tracking"] is None  # nothing without a pose yet
        for i, frame in enumerate([*frames[:4], far]):
            query = "&".join(p for p in frame_query(frame).split("&") if not p.startswith("pose="))
            url = f"{server}/sessions/{session}/frames?{query}"
            status, answer = call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")
            assert status == 202, answer
            wait_fused(server, session, i + 1)
        told = []
        while len(told) < 5:
            message = receive(ws)
            if message["type"] == "frame":
                told.append((message["seq"], message["accepted"], message["tracking"]))
                tracked = message["seq"] in (1, 2, 3)  # frame 0 defines the world; 400 is not fused
                assert (message["pose_sigma_m"] is not None) == tracked, message
                assert not tracked or (0 < message["pose_sigma_m"] < 0.005 and 0 < message["pose_sigma_deg"] < 0.5)
    # seq 400 looks at what frames 0-3 barely saw: not fused, and the session says it is lost
    assert told == [(seq, True, "tracking") for seq in range(4)] + [(400, False, "lost")]
    info = call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]
    assert info["tracking"] == "lost" and info["frames_integrated"] == 4 and info["frames_rejected"] == 1
    text = call("GET", f"{server}/metrics", token=ALPHA)[1].decode()
    states = {
        s.labels["state"]: s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.name == "scanfuse_tracking" and s.labels.get("session") == session
    }
    assert states == {"tracking": 0.0, "lost": 1.0, "relocalizing": 0.0}


def test_live_statistics_estimate_the_cloud_as_it_is_while_the_refresh_lags(frames: list[Any]) -> None:
    """With the cells' statistics held back (no refresh can finish), the live stats are an estimate of the cloud as
    it is, within their standard errors of the exact statistic; once frames stop they are the exact one."""
    from service.live.hub import LiveHub, Subscriber
    from service.live.protocol import frame_message
    from service.pipeline import ScanSession
    from tests.utils.server import as_the_server_sees_it

    pushed = [as_the_server_sees_it(f) for f in frames[:3]]
    reference = ScanSession(voxel_size=0.01)
    for frame in pushed:
        reference.add_frame(frame)
    reference.cloud.refresh()
    exact_mean, exact_share, exact_cells, _ = reference.cloud.confidence_summary(0.7)

    # shedding off: the reference fuses every frame at full resolution. A frame is pushed once the one before is
    # counted, which can be before the worker is done with it (its listeners), and on a loaded machine the rules
    # would fuse it coarser (this test is about the live statistics, not the stride)
    limits = SessionLimits(shed_latency_s=math.inf, shed_idle_latency_s=math.inf, shed_frame_share=0.0)
    session = SessionManager(queue_size=8, region_options={}, points_options={}, data_dir=None, limits=limits).create(
        station="s", source={"kind": "push"}, voxel_size=0.01, fidelity=True
    )
    loop = asyncio.new_event_loop()
    hub = LiveHub(session, stats_interval_s=0.05, regions_interval_s=1.0, coverage_threshold=0.7)
    hub.start(Subscriber(loop, LiveOptions(regions_limit=0)))

    def stats_when(ok: Any) -> dict[str, Any]:
        deadline = time.monotonic() + 30
        while not ((stats := hub.state().stats) is not None and ok(stats)):
            assert time.monotonic() < deadline, stats
            time.sleep(0.01)
        return stats

    try:
        with session.scan.cloud._refresh_lock:  # every refresh waits: the cells' statistics stay as they were
            for k, frame in enumerate(pushed):
                session.push(frame)
                while session.scan.summary.frames < k + 1:
                    time.sleep(0.005)
            live = stats_when(lambda s: s["frames_integrated"] == 3 and s["estimate"] is not None)
        assert session.scan.summary.points == reference.summary.points  # the same frames, at the same stride
        assert live["refresh_stale_frames"] == 3 and live["stale_frames"] == 0 and live["cells"] == exact_cells
        estimate = live["estimate"]
        assert 0 < estimate["sampled_cells"] < exact_cells
        assert abs(live["mean_confidence"] - exact_mean) < 4 * estimate["mean_confidence_se"] + 1e-6
        assert abs(live["coverage"] - exact_share) < 4 * estimate["coverage_se"] + 1e-6
        last_frame = hub.state().frame  # a frame message carries the estimate's figures and its standard error
        assert last_frame is not None
        message = frame_message(last_frame, live)
        assert message["mean_confidence"] == live["mean_confidence"] and message["stale_frames"] == 0
        assert message["mean_confidence_se"] == estimate["mean_confidence_se"]
        final = stats_when(lambda s: s["estimate"] is None and s["stale_frames"] == 0)  # a second after the last
        assert final["mean_confidence"] == pytest.approx(exact_mean, abs=1e-6)
        assert final["coverage"] == pytest.approx(exact_share, abs=1e-6) and final["refresh_stale_frames"] == 0
        assert frame_message(last_frame, final)["mean_confidence_se"] is None  # exact: no error to tell
    finally:
        hub.close()
        hub.join(5)
        session.stop()
        loop.close()


def test_a_frame_due_for_statistics_carries_them_as_of_itself(frames: list[Any]) -> None:
    """While frames come, the statistics are computed after a frame is fused and before it is told, at most once per
    interval: the message of the first frame an interval after the last computation carries them as of that frame
    (0 frames behind), those of the frames within the interval lag by the frames since; the frames fused after the
    last computation of a burst are caught up between frames, without putting off the worker's next."""
    from service.live.hub import LiveHub, Subscriber
    from service.live.protocol import frame_message
    from tests.utils.server import as_the_server_sees_it

    pushed = [as_the_server_sees_it(f) for f in frames[:6]]
    interval = 4.0  # the frames pushed back to back fit in it many times over
    session = SessionManager(queue_size=8, region_options={}, points_options={}, data_dir=None).create(
        station="s", source={"kind": "push"}, voxel_size=0.02, fidelity=True
    )
    loop = asyncio.new_event_loop()
    hub = LiveHub(session, stats_interval_s=interval, regions_interval_s=30.0, coverage_threshold=0.7)
    hub.start(Subscriber(loop, LiveOptions(regions_limit=0)))
    told: list[tuple[int, dict[str, Any]]] = []  # (frames fused, the message) as each frame is told
    session.listeners.append(lambda e: told.append((e["frames_integrated"], frame_message(e, hub.state().stats))))

    def push_fused(frame: Any) -> float:
        """Push a frame and wait until it was told (the listeners run after the frame is counted)."""
        count = len(told)
        session.push(frame)
        while len(told) == count:
            time.sleep(0.002)
        return time.monotonic()

    try:
        started = time.monotonic()
        for frame in pushed[:4]:  # back to back: the first is due, the others come within the interval
            last = push_fused(frame)
        assert last - started < interval, "the machine fused 4 frames slower than the test assumes"
        assert [m["stale_frames"] for _, m in told] == [0, 1, 2, 3]
        assert all(m["mean_confidence"] is not None and m["cells"] for _, m in told)
        # the three frames after the computation are caught up once a frame interval passes without a frame
        deadline = time.monotonic() + 30
        while (stats := hub.state().stats) is None or stats["frames_integrated"] < 4:
            assert time.monotonic() < deadline, stats
            time.sleep(0.01)
        assert time.monotonic() - last >= interval - 0.5 and stats["stale_frames"] == 0
        # over an interval after the worker's last computation: due again, told as of itself (the computation
        # between frames, just now, does not put it off)
        push_fused(pushed[4])
        assert told[-1][0] == 5 and told[-1][1]["stale_frames"] == 0 and told[-1][1]["refresh_stale_frames"] >= 0
    finally:
        hub.close()
        hub.join(5)
        session.stop()
        loop.close()


def test_live_regions_follow_the_refreshes_while_frames_come(frames: list[Any]) -> None:
    """While frames come, the live regions are those of the statistics as of the last refresh, so they are computed
    again only once a refresh has finished (positions and weights alone move between two): with every refresh
    held back, seconds of frames bring no new regions; once one finishes they follow, and once frames stop they are
    up to date (what a REST read says)."""
    from service.live.hub import LiveHub, Subscriber
    from tests.utils.server import as_the_server_sees_it

    pushed = [as_the_server_sees_it(f) for f in frames[:8]]
    session = SessionManager(queue_size=8, region_options={}, points_options={}, data_dir=None).create(
        station="s", source={"kind": "push"}, voxel_size=0.02, fidelity=True
    )
    loop = asyncio.new_event_loop()
    hub = LiveHub(session, stats_interval_s=0.05, regions_interval_s=1.0, coverage_threshold=0.7)
    hub.start(Subscriber(loop, LiveOptions(regions_limit=5)))

    def stream_for(seconds: float) -> None:
        """Push frames one after the other (each once fused) for ``seconds``: never a second without one."""
        end = time.monotonic() + seconds
        for frame in itertools.cycle(pushed):
            count = session.scan.summary.frames
            session.push(frame)
            while session.scan.summary.frames == count:
                time.sleep(0.005)
            if time.monotonic() > end:
                return

    def regions_version() -> int:
        return hub.state().regions_version

    try:
        deadline = time.monotonic() + 30
        while regions_version() < 1:  # the first subscriber's regions, at once (an empty cloud)
            assert time.monotonic() < deadline
            time.sleep(0.01)
        first = regions_version()
        with session.scan.cloud._refresh_lock:  # every refresh waits: the statistics stay as they were
            stream_for(2.5)  # a regions interval would have let 2 computations through
            assert regions_version() == first and session.scan.cloud.refreshes == 0
        stream_for(2.0)  # the live refresh held back finishes now, and the regions follow it
        assert session.scan.cloud.refreshes >= 1 and regions_version() > first
        fused = session.scan.summary.frames - session.scan.summary.frames_rejected
        deadline = time.monotonic() + 30
        # a second after the last frame: computed once more, up to date (no longer stale, nothing computing)
        while hub._regions_stale or hub._busy or (state := hub.state()).regions_frames != fused:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        rest = session.regions()  # the statistics up to date (nothing queued), as a REST read takes them
        assert [(r.id, r.cell_count) for r in state.regions] == [(r.id, r.cell_count) for r in rest] and rest
    finally:
        hub.close()
        hub.join(5)
        session.stop()
        loop.close()
