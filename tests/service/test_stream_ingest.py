"""``WS /sessions/{id}/ingest`` on a real server: frames sent ahead of their acknowledgements, each acknowledged
once journaled, in order; bad messages refused with the POST route's status and a reason, the connection kept."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from ingest import DepthFrame, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.pipeline import ScanSession
from tests.utils.server import (
    ALPHA,
    BETA,
    as_the_server_sees_it,
    call,
    png16,
    png_header,
    running_server,
)
from tests.utils.server import stream_message as message

pytestmark = pytest.mark.timeout(300)


def ingest(server: str, session: str, token: str = ALPHA) -> ClientConnection:
    url = f"{server.replace('http', 'ws')}/sessions/{session}/ingest"
    return connect(url, additional_headers={"Authorization": f"Bearer {token}"}, proxy=None, open_timeout=10)


def new_session(server: str) -> str:
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    assert status == 201
    return str(created["id"])


def wait_for_frames(server: str, session: str, count: int) -> dict[str, Any]:
    deadline = time.monotonic() + 120
    while True:
        status, info = call("GET", f"{server}/sessions/{session}", token=ALPHA)
        assert status == 200
        if info["frames_integrated"] + info["frames_rejected"] >= count or time.monotonic() > deadline:
            return dict(info)
        time.sleep(0.1)


def test_frames_sent_ahead_are_acknowledged_in_order_and_fused_as_sent(shedding_server: str) -> None:
    """With the default settings: frames may be fused at a coarser stride while fusion is behind, and the
    acknowledgements say which."""
    server = shedding_server
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:6]
    session = new_session(server)
    with ingest(server, session) as ws:
        for frame in frames:  # all sent before any acknowledgement is read
            ws.send(message(png_header(frame), png16(frame.depth)))
        acks = [json.loads(ws.recv(timeout=60)) for _ in frames]
    assert [a["type"] for a in acks] == ["ack"] * len(frames)
    assert [a["seq"] for a in acks] == [f.seq for f in frames]
    info = wait_for_frames(server, session, len(frames))
    assert info["frames_received"] == len(frames) and info["frames_integrated"] == len(frames)
    # the raw frames fused at the strides the acknowledgements named: the same points
    reference = ScanSession(voxel_size=0.01, points_options={"min_depth_m": 0.1, "max_depth_m": 8.0})
    for frame, ack in zip(frames, acks, strict=True):
        reference.add_frame(as_the_server_sees_it(frame), stride=ack["stride"])
    assert info["points"] == reference.summary.points
    assert sum(info["strides"].values()) == len(frames)


def test_bad_messages_are_refused_with_a_reason_and_the_stream_goes_on(server: str) -> None:
    frame = next(iter(open_source("recording", path=sample_path(DEFAULT_RECORDING))))
    body = png16(frame.depth)
    session = new_session(server)
    with ingest(server, session) as ws:
        ws.send("not a frame")
        refusals = [json.loads(ws.recv(timeout=60))]
        for bad in (
            b"\x00\x00",  # no header length
            struct.pack(">I", 10**6) + b"{}",  # a header longer than the message
            message({**png_header(frame), "fx": None}, body),  # a PNG without its intrinsics
            message({**png_header(frame), "fov": 60}, body),  # an unknown field
            message({**png_header(frame), "pose": [1.0] * 15}, body),  # 15 numbers
            message({**png_header(frame), "content_type": "image/jpeg"}, body),
            message(png_header(frame), b"not a png"),
        ):
            ws.send(bad)
            refusals.append(json.loads(ws.recv(timeout=60)))
        ws.send(message(png_header(frame), body))
        accepted = json.loads(ws.recv(timeout=60))
    assert [r["type"] for r in refusals] == ["refused"] * 8
    assert all(r["status"] == 422 for r in refusals)
    details = [r["detail"] for r in refusals]
    assert "binary" in details[0] and "4-byte" in details[1] and "exceeds" in details[2]
    assert "fx" in details[3] and "fov" in details[4] and "pose" in details[5] and "content_type" in details[6]
    assert refusals[7]["seq"] == frame.seq
    assert accepted["type"] == "ack" and accepted["seq"] == frame.seq
    info = wait_for_frames(server, session, 1)
    assert info["frames_received"] == 1 and info["frames_integrated"] == 1  # nothing of the refused ones counted


def test_another_stations_session_or_no_token_is_closed_with_the_live_streams_codes(server: str) -> None:
    session = new_session(server)
    codes = []
    for token in (BETA, "wrong-token"):
        with ingest(server, session, token) as ws, pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
        assert closed.value.rcvd is not None
        codes.append(closed.value.rcvd.code)
    assert codes == [4404, 1008]


def test_websockets_are_not_compressed_unless_the_setting_asks(server: str, tmp_path: Path) -> None:
    """The client offers permessage-deflate (websockets does by default); the server takes it only with
    SCANFUSE_SERVER__WS_COMPRESSION: compressing frames would cost the CPU fusion needs."""
    with ingest(server, new_session(server)) as ws:
        assert ws.response is not None and ws.response.headers.get("Sec-WebSocket-Extensions") is None
    env = {
        "SCANFUSE_TOKENS": f"alpha={ALPHA}",
        "SCANFUSE_DATA_DIR": str(tmp_path / "data"),
        "SCANFUSE_SERVER__WS_COMPRESSION": "true",
    }
    with running_server(tmp_path / "serve.log", env, "--no-default-session") as base:
        with ingest(base, new_session(base)) as ws:
            assert ws.response is not None
            assert "permessage-deflate" in ws.response.headers.get("Sec-WebSocket-Extensions", "")


def test_a_full_queue_refuses_with_when_a_place_frees_and_the_frames_sent_again_are_taken(tmp_path: Path) -> None:
    """A session queueing 2 frames, sent 8 at once: the frames it cannot queue are refused with 429 and a
    retry_after_s from the frame being fused (under the POST route's whole second); sent again after it, they are
    taken, and every frame is fused once."""
    recording = open_source("recording", path=sample_path(DEFAULT_RECORDING))
    frames = [f for f in recording if isinstance(f, DepthFrame)][:8]
    env = {
        "SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}",
        "SCANFUSE_DATA_DIR": str(tmp_path / "data"),
        "SCANFUSE_SERVER__MAX_FRAME_BYTES": "2000000",
        "SCANFUSE_SERVER__QUEUE_SIZE": "2",
        "SCANFUSE_SERVER__MAX_SHED_STRIDE": "1",
    }
    with running_server(tmp_path / "serve.log", env, "--no-default-session") as server:
        session = new_session(server)
        by_seq = {f.seq: f for f in frames}
        refused: list[dict[str, Any]] = []
        with ingest(server, session) as ws:
            for frame in frames:
                ws.send(message(png_header(frame), png16(frame.depth)))
            answers = [json.loads(ws.recv(timeout=60)) for _ in frames]
            assert [a["seq"] for a in answers] == [f.seq for f in frames]  # answered in the order sent
            waiting = [a for a in answers if a["type"] == "refused"]
            while waiting:
                refused += waiting
                assert {a["status"] for a in waiting} == {429}, waiting
                time.sleep(max(a["retry_after_s"] for a in waiting))
                for a in waiting:
                    ws.send(message(png_header(by_seq[a["seq"]]), png16(by_seq[a["seq"]].depth)))
                waiting = [a for a in (json.loads(ws.recv(timeout=60)) for _ in waiting) if a["type"] == "refused"]
        assert refused, "a queue of 2 took 8 frames sent at once"
        assert all(0.01 <= a["retry_after_s"] < 1.0 for a in refused), refused
        info = wait_for_frames(server, session, len(frames))
    assert info["frames_received"] == len(frames) and info["frames_integrated"] == len(frames)
    reference = ScanSession(voxel_size=0.01, points_options={"min_depth_m": 0.1, "max_depth_m": 8.0})
    for frame in frames:
        reference.add_frame(as_the_server_sees_it(frame))
    assert info["points"] == reference.summary.points
