"""The HTTP API against a real uvicorn server on a loopback port (`scanfuse serve`), with real frames."""

from __future__ import annotations

import io
import itertools
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from ingest import frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from tests.utils.server import ALPHA, BETA, call, frame_query, free_port, png16, server_process

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def pushed(server: str) -> tuple[str, list[Any]]:
    """A push session that received the first 5 frames of the shipped recording, fused."""
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    assert status == 201, created
    session = created["id"]
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:5]
    for frame in frames:
        url = f"{server}/sessions/{session}/frames?{frame_query(frame)}"
        for _ in range(200):
            status, answer = call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")
            if status != 429:
                break
            time.sleep(0.1)
        assert status == 202, answer
    deadline = time.monotonic() + 120
    while True:
        status, info = call("GET", f"{server}/sessions/{session}", token=ALPHA)
        if info["frames_integrated"] + info["frames_rejected"] == 5 or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    return session, frames


def test_a_push_session_fuses_real_frames_and_serves_cloud_maps_and_regions(
    server: str, pushed: tuple[str, list[Any]]
) -> None:
    session, frames = pushed
    status, info = call("GET", f"{server}/sessions/{session}", token=ALPHA)
    assert status == 200 and info["state"] == "running" and info["journal_damage"] is None  # a clean journal
    assert info["frames_integrated"] == 5 and info["frames_rejected"] == 0
    expected = sum(len(frame_to_points(f, min_depth_m=0.1, max_depth_m=8.0)) for f in frames)
    assert info["points"] == expected  # PNG in millimetres is exact for these Kinect frames
    assert info["cells"] > 10_000 and 0 < info["mean_confidence"] < 1

    assert info["stale_frames"] == 0  # nothing waits: the statistics are up to date

    status, cloud = call("GET", f"{server}/sessions/{session}/cloud?max_points=5000", token=ALPHA)
    assert status == 200 and cloud["cells"] == info["cells"]
    positions = np.array(cloud["positions"])
    assert len(positions) == len(range(0, cloud["cells"], cloud["step"])) and positions.shape[1] == 3
    assert sum(cloud["count"]) > 0 and all(0 <= c <= 1 for c in cloud["confidence"])
    whole = call("GET", f"{server}/sessions/{session}/cloud?max_points=5000000", token=ALPHA)[1]
    assert abs(np.mean(whole["confidence"]) - info["mean_confidence"]) < 1e-4  # the status' mean: the cloud's

    status, regions = call("GET", f"{server}/sessions/{session}/regions?limit=20", token=ALPHA)
    assert status == 200 and 0 < len(regions) <= 20
    assert [r["gain"] for r in regions] == sorted((r["gain"] for r in regions), reverse=True)
    again = call("GET", f"{server}/sessions/{session}/regions?limit=20", token=ALPHA)[1]
    assert [r["id"] for r in again] == [r["id"] for r in regions]  # ids persist while nothing changes

    centre = ",".join(f"{v:.4f}" for v in positions[len(positions) // 2])
    status, slice_ = call(
        "GET", f"{server}/sessions/{session}/maps/likelihood?origin={centre}&axis=z&extent=0.5&resolution=32",
        token=ALPHA,
    )  # fmt: skip
    assert status == 200 and slice_["shape"] == [32, 32] and np.max(slice_["values"]) > 0
    query = f"origin={centre}&normal=0,0.2,1&extent=0.5&resolution=24&format=png"
    status, png = call("GET", f"{server}/sessions/{session}/maps/confidence?{query}", token=ALPHA)
    assert status == 200 and Image.open(io.BytesIO(png)).size == (24, 24)
    status, answer = call(
        "GET", f"{server}/sessions/{session}/maps/likelihood?origin={centre}&normal=0,0,0", token=ALPHA
    )
    assert status == 422 and "zero vector" in json.dumps(answer)
    status, queried = call(
        "POST", f"{server}/sessions/{session}/maps/likelihood/query", token=ALPHA,
        body={"points": [*positions[:50].tolist(), [100.0, 100.0, 100.0]]},
    )  # fmt: skip
    assert status == 200 and np.median(queried["values"][:50]) > 0 and queried["values"][-1] == 0
    near = {"points": positions[:50].tolist()}
    named = [call("POST", f"{server}/sessions/{session}/maps/{kind}/query", token=ALPHA, body=near)[1] for kind in
             ("uncertainty", "confidence")]  # fmt: skip
    assert named[0]["values"] == named[1]["values"] and named[0]["kind"] == "uncertainty"  # one map, two names
    for far in ([1.7976931348623157e308, 0.0, 0.0], [0.0, -2e3, 0.0]):  # the first gave a 500 (inf distances)
        status, answer = call(
            "POST", f"{server}/sessions/{session}/maps/confidence/query", token=ALPHA, body={"points": [far]}
        )
        assert status == 422 and "points" in json.dumps(answer) and "1000" in json.dumps(answer), answer


def test_a_cloud_download_follows_the_cloud_and_repeats_while_it_is_unchanged(server: str) -> None:
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    assert status == 201, created
    session = created["id"]
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:2]
    cloud = f"{server}/sessions/{session}/cloud?max_points=5000000"
    seen = []
    for number, frame in enumerate(frames, start=1):
        url = f"{server}/sessions/{session}/frames?{frame_query(frame)}"
        assert call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")[0] == 202
        deadline = time.monotonic() + 120
        while call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]["frames_integrated"] < number:
            assert time.monotonic() < deadline, "the frame was not fused in 2 minutes"
            time.sleep(0.1)
        info = call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]
        first, again = call("GET", cloud, token=ALPHA)[1], call("GET", cloud, token=ALPHA)[1]
        assert first == again and first["cells"] == info["cells"] == len(first["positions"])
        assert abs(np.mean(first["confidence"]) - info["mean_confidence"]) < 1e-4
        seen.append(first)
    assert seen[1]["cells"] > seen[0]["cells"]  # the second frame's cells are in the second download
    assert call("DELETE", f"{server}/sessions/{session}", token=ALPHA)[0] == 204


def test_tokens_and_ownership(server: str, pushed: tuple[str, list[Any]]) -> None:
    session, _ = pushed
    assert call("GET", f"{server}/health")[0] == 200
    assert call("GET", f"{server}/sessions/{session}")[0] == 401
    assert call("GET", f"{server}/sessions/{session}", token="not-a-token-at-all")[0] == 401
    assert call("GET", f"{server}/sessions/{session}", token=BETA)[0] == 404  # another station's session
    assert session not in [s["id"] for s in call("GET", f"{server}/sessions", token=BETA)[1]]
    assert session in [s["id"] for s in call("GET", f"{server}/sessions", token=ALPHA)[1]]


@pytest.mark.parametrize(
    ("case", "expected", "fragment"),
    [
        ("wrong content type", 415, "image/png"),
        ("not a png", 422, "the frame"),
        ("8-bit png", 422, "16-bit"),
        ("missing fx", 422, "fx"),
        ("short pose", 422, "pose"),
        ("not a rotation", 422, "rotation"),
        ("oversize", 413, "exceeds the limit"),
        ("unknown session", 404, "no session"),
    ],
)
def test_bad_frames_get_a_4xx_that_names_the_problem_and_the_session_goes_on(
    server: str, pushed: tuple[str, list[Any]], case: str, expected: int, fragment: str
) -> None:
    session, frames = pushed
    frame = frames[0]
    good_png = png16(frame.depth)
    target, query, body, content_type = session, frame_query(frame), good_png, "image/png"
    if case == "wrong content type":
        content_type = "application/octet-stream"
    elif case == "not a png":
        body = b"\x89PNG\r\n\x1a\nthis is not really a png"
    elif case == "8-bit png":
        buffer = io.BytesIO()
        Image.fromarray(np.zeros((48, 64), np.uint8)).save(buffer, format="PNG")
        body = buffer.getvalue()
    elif case == "missing fx":
        query = "&".join(p for p in query.split("&") if not p.startswith("fx="))
    elif case == "short pose":
        query = frame_query(frame).replace("pose=", "pose=1,")
        query = query.split("&pose=")[0] + "&pose=" + ",".join(["0"] * 15)
    elif case == "not a rotation":
        query = query.split("&pose=")[0] + "&pose=" + ",".join(str(v) for v in np.diag([2.0, 1, 1, 1]).ravel())
    elif case == "oversize":
        body = good_png + b"\0" * 2_000_000
    elif case == "unknown session":
        target = "nosuchsession"
    before = call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]
    status, answer = call(
        "POST", f"{server}/sessions/{target}/frames?{query}", token=ALPHA, body=body, content_type=content_type
    )
    assert status == expected, answer
    assert fragment in json.dumps(answer)
    after = call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]
    assert after["state"] == "running" and after["frames_integrated"] == before["frames_integrated"]


def test_sessions_from_sources_and_bad_session_requests(server: str) -> None:
    status, created = call(
        "POST", f"{server}/sessions", token=BETA,
        body={"source": {"kind": "synthetic", "scene": "sphere", "frames": 3}, "voxel_size_m": 0.01},
    )  # fmt: skip
    assert status == 201
    deadline = time.monotonic() + 60
    while (info := call("GET", f"{server}/sessions/{created['id']}", token=BETA)[1])["state"] == "running":
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert info["state"] == "stopped" and info["frames_integrated"] == 3 and info["cells"] > 100
    assert call("DELETE", f"{server}/sessions/{created['id']}", token=BETA)[0] == 204
    assert call("GET", f"{server}/sessions/{created['id']}", token=BETA)[0] == 404

    for body, fragment in [
        ({"source": {"kind": "recording"}}, "recording.path: Field required"),
        ({"source": {"kind": "recording", "path": str(sample_path("bunny").parent / "gone")}}, "no such recording"),
        ({"source": {"kind": "lidar"}}, "kind"),
        ({"source": {"kind": "push"}, "voxel_size_m": -1}, "voxel_size_m"),
    ]:
        status, answer = call("POST", f"{server}/sessions", token=BETA, body=body)
        assert status == 422 and fragment in json.dumps(answer), (body, answer)


def test_by_default_the_server_replays_the_shipped_recording_in_a_loop(tmp_path: Any) -> None:
    port = free_port()
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    env = {k: v for k, v in os.environ.items() if not k.startswith("SCANFUSE_")}
    env["SCANFUSE_DATA_DIR"] = str(tmp_path / "data")
    with (tmp_path / "serve.log").open("w") as log:
        process = subprocess.Popen(
            [script, "serve", "--port", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT
        )
        try:
            base = f"http://127.0.0.1:{port}"
            deadline = time.monotonic() + 90
            integrated = 0
            while time.monotonic() < deadline:
                try:
                    status, sessions = call("GET", f"{base}/sessions")  # no tokens configured: local use
                except OSError:
                    time.sleep(0.2)
                    continue
                assert status == 200 and len(sessions) == 1 and sessions[0]["source"]["kind"] == "recording"
                integrated = sessions[0]["frames_integrated"]
                if integrated >= 50:  # more than the recording's 45 frames: it looped
                    break
                time.sleep(0.5)
            assert integrated >= 50 and sessions[0]["state"] == "running"
        finally:
            process.terminate()
            process.wait(timeout=20)
    refused = subprocess.run(
        [script, "serve", "--host", "0.0.0.0"], env=env, capture_output=True, text=True, timeout=60
    )
    assert refused.returncode == 2 and "refusing to bind 0.0.0.0 without station tokens" in refused.stderr


def test_depthai_imgframes_are_accepted_as_they_come_from_the_device(server: str) -> None:
    """The messages of the shipped recording are ImgFrames serialized by DepthAI's own RecordMessage."""
    from mcap.reader import make_reader

    with open(sample_path(DEFAULT_RECORDING) / "depth.mcap", "rb") as fh:
        payloads = [message.data for _, _, message in itertools.islice(make_reader(fh).iter_messages(), 3)]
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:3]
    status, created = call("POST", f"{server}/sessions", token=BETA, body={"source": {"kind": "push"}})
    session = created["id"]
    for payload, frame in zip(payloads, frames, strict=True):
        pose = ",".join(f"{v:.17g}" for v in frame.pose.ravel())  # type: ignore[union-attr]
        url = f"{server}/sessions/{session}/frames?pose={pose}"
        status, answer = call("POST", url, token=BETA, body=payload, content_type="application/x-protobuf")
        assert status == 202 and answer["seq"] == frame.seq, answer
    deadline = time.monotonic() + 60
    while (info := call("GET", f"{server}/sessions/{session}", token=BETA)[1])["frames_integrated"] < 3:
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert info["points"] == sum(len(frame_to_points(f, min_depth_m=0.1, max_depth_m=8.0)) for f in frames)
    status, answer = call(
        "POST",
        f"{server}/sessions/{session}/frames",
        token=BETA,
        body=b"\xff\x00garbage",
        content_type="application/x-protobuf",
    )
    assert status == 422 and "ImgFrame" in json.dumps(answer)
    status, answer = call(
        "POST", f"{server}/sessions/{session}/frames", token=BETA, body=png16(frames[0].depth), content_type="image/png"
    )
    assert status == 422 and "fx, fy, cx and cy" in json.dumps(answer)


def test_oversize_json_bodies_are_refused_before_they_are_read(server: str) -> None:
    big = {"points": [[0.0, 0.0, 0.0]] * 120_000}  # ~2.4 MB of JSON, over this server's 2 MB limit
    status, answer = call("POST", f"{server}/sessions/anything/maps/likelihood/query", token=ALPHA, body=big)
    assert status == 413 and "exceeds the limit" in json.dumps(answer)


def test_what_the_live_page_reads_binary_cloud_slice_axes_sources(server: str, pushed: tuple[str, list[Any]]) -> None:
    session, _ = pushed
    status, cloud = call("GET", f"{server}/sessions/{session}/cloud?max_points=4000", token=ALPHA)
    request = urllib.request.Request(
        f"{server}/sessions/{session}/cloud?max_points=4000&format=bin", headers={"Authorization": f"Bearer {ALPHA}"}
    )
    with urllib.request.urlopen(request, timeout=60) as response:
        rows = np.frombuffer(response.read(), dtype="<f4").reshape(-1, 4)
        headers = response.headers
    assert int(headers["X-Cells"]) == cloud["cells"] and int(headers["X-Step"]) == cloud["step"]
    assert float(headers["X-Voxel-Size"]) == call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]["voxel_size_m"]
    np.testing.assert_allclose(rows[:, :3], cloud["positions"], atol=1e-5)
    np.testing.assert_allclose(rows[:, 3], cloud["confidence"], atol=1e-4)

    centre = ",".join(f"{v:.4f}" for v in rows[len(rows) // 2, :3])
    request = urllib.request.Request(
        f"{server}/sessions/{session}/maps/likelihood?origin={centre}&normal=1,1,0&extent=0.4&resolution=16&format=npy",
        headers={"Authorization": f"Bearer {ALPHA}"},
    )
    with urllib.request.urlopen(request, timeout=60) as response:
        values = np.load(io.BytesIO(response.read()))
        u = np.array(response.headers["X-Slice-U"].split(","), dtype=float)
        v = np.array(response.headers["X-Slice-V"].split(","), dtype=float)
        top = float(response.headers["X-Slice-Max"])
    from fusion import plane_points

    points = plane_points([float(c) for c in centre.split(",")], [1, 1, 0], extent=0.4, resolution=16)
    assert np.allclose(points[0, 1] - points[0, 0], u * 0.4 / 16, atol=1e-6)  # columns run along u
    assert np.allclose(points[0, 0] - points[1, 0], v * 0.4 / 16, atol=1e-6)  # rows run down from +v
    assert np.allclose(np.cross(u, v), np.array([1, 1, 0]) / np.sqrt(2), atol=1e-5)  # u x v = the normal
    assert top == pytest.approx(float(values.max()), rel=1e-5) and top > 0

    status, sources = call("GET", f"{server}/sources", token=ALPHA)
    assert status == 200 and {s["source"]["kind"] for s in sources} >= {"recording", "oak", "synthetic", "push"}
    assert call("GET", f"{server}/sources")[0] == 401
    recording = next(s["source"] for s in sources if s["source"]["kind"] == "recording")
    assert os.path.isdir(recording["path"])


def test_the_live_page_and_its_vendored_javascript_are_served_without_a_cdn(server: str) -> None:
    status, page = call("GET", f"{server}/")
    assert status == 200 and b"/static/app.js" in page and b"importmap" in page
    assert b"http://" not in page and b"https://" not in page  # nothing from the internet
    assert call("GET", f"{server}/view/some-session")[1] == page
    for path in ("app.js", "style.css", "vendor/three.module.min.js", "vendor/three.core.min.js"):
        status, body = call("GET", f"{server}/static/{path}")
        assert status == 200 and len(body) > 1000, path
    status, script = call("GET", f"{server}/static/app.js")
    assert b"https://" not in script and b"from 'three'" in script


# wrong tokens with characters beyond ASCII: latin-1 (one byte each on the wire) and UTF-8 (sent as its bytes)
NON_ASCII_TOKENS = ("gamma-tökén-9999", "gamma-✓-token-9999".encode().decode("latin-1"))


def protected_routes() -> list[tuple[str, str]]:
    """(method, path with every path parameter 'x') of every HTTP route that needs a token, read from the app."""
    from fastapi.routing import APIRoute

    from service.api.routes import ROUTERS

    public = {"/health", "/", "/view/{session_id}"}
    routes = [r for router in ROUTERS for r in router.routes if isinstance(r, APIRoute) and r.path not in public]
    return [(m, r.path.replace("{kind}", "confidence").format_map({"session_id": "x", "job_id": "x"})) for r in routes
            for m in sorted(r.methods) if m != "HEAD"]  # fmt: skip


def test_non_ascii_tokens_are_refused_with_401_on_every_protected_route(server: str) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    routes = protected_routes()
    assert len(routes) >= 18
    for token in NON_ASCII_TOKENS:
        for method, path in routes:
            status, answer = call(method, f"{server}{path}", token=token, body=b"{}", content_type="application/json")
            assert status == 401, (method, path, token, status, answer)
    live = f"{server.replace('http', 'ws')}/sessions/x/live"
    for headers, query in (({"Authorization": f"Bearer {NON_ASCII_TOKENS[0]}"}, ""), ({}, "?token=gamma-%E2%9C%93-9")):
        with connect(live + query, open_timeout=10, additional_headers=headers) as ws:
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008, (headers, query, closed.value)


def peak_rss_bytes(pid: int) -> int:
    """The process's peak resident memory (VmHWM), bytes."""
    status = Path(f"/proc/{pid}/status").read_text()
    line = next(x for x in status.splitlines() if x.startswith("VmHWM:"))
    return int(line.split()[1]) * 1024


def test_an_unauthenticated_large_body_is_refused_before_it_is_read_and_json_has_its_own_limit(tmp_path: Any) -> None:
    env = {"SCANFUSE_TOKENS": f"alpha={ALPHA}", "SCANFUSE_DATA_DIR": str(tmp_path / "data")}
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (process, base):
        body = json.dumps({"vertices": [[0.123456, 0.123456, 0.123456]] * 400_000, "weights": [1.0] * 400_000}).encode()
        assert 14e6 < len(body) < 16e6  # under the 16 MiB frame limit
        call("GET", f"{base}/sessions", token=ALPHA)  # the server's own memory, warmed up
        before = peak_rss_bytes(process.pid)
        for token in (None, "gamma-token-9999", "gamma-tökén-9999"):
            start = time.perf_counter()
            status, answer = call(
                "POST", f"{base}/sessions/x/compare", token=token, body=body, content_type="application/json"
            )
            elapsed = time.perf_counter() - start
            assert status == 401, (token, status, answer)
            assert elapsed < 0.5, (token, elapsed)  # parsing it first took ~1.8 s
        png = b"\x89PNG" + b"\0" * 15_000_000  # a frame of the same size: also refused from its headers
        status, _ = call("POST", f"{base}/sessions/x/frames", token=None, body=png, content_type="image/png")
        assert status == 401
        assert peak_rss_bytes(process.pid) - before < 40e6  # parsing it first took ~195 MB
        status, answer = call(
            "POST", f"{base}/sessions/x/compare", token=ALPHA, body=body, content_type="application/json"
        )
        assert status == 413 and "SCANFUSE_SERVER__MAX_JSON_BYTES" in answer["detail"], answer
        assert call("GET", f"{base}/health")[0] == 200


def test_hostile_floats_get_a_4xx_naming_the_parameter(server: str, pushed: tuple[str, list[Any]]) -> None:
    session, frames = pushed
    maps = f"{server}/sessions/{session}/maps/confidence?origin=0,0,1&resolution=8&extent=2"
    status, answer = call("GET", f"{maps}&normal=1e-170,0,0", token=ALPHA)
    assert status == 422 and "normal" in answer["detail"], answer
    status, tiny = call("GET", f"{maps}&normal=1e-99,0,0", token=ALPHA)  # a short direction: the x axis
    assert status == 200, tiny
    assert tiny["values"] == call("GET", f"{maps}&axis=x", token=ALPHA)[1]["values"]
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
    url = f"{server}/sessions/{created['id']}/frames?{frame_query(frames[0])}"
    for name, value in (("fx", "1e-300"), ("fy", "1e-300"), ("fx", "1e300"), ("cx", "1e300")):
        status, answer = call(
            "POST", f"{url}&{name}={value}", token=ALPHA, body=png16(frames[0].depth), content_type="image/png"
        )  # the query's last value wins
        assert status == 422 and name in answer["detail"], (name, value, status, answer)
    import dataclasses

    from ingest.frame_codecs import encode_img_frame

    K = frames[0].K.copy()
    K[0, 0] = K[1, 1] = 5.85e7  # a valid pinhole matrix, but beyond FOCAL_RANGE_PX as a PNG's fx would be
    huge_focal = dataclasses.replace(frames[0], K=K)
    status, answer = call(
        "POST", f"{server}/sessions/{created['id']}/frames", token=ALPHA, body=encode_img_frame(huge_focal),
        content_type="application/x-protobuf",
    )  # fmt: skip
    assert status == 422 and "ImgFrame's intrinsics: fx" in answer["detail"], (status, answer)
    for body in (
        {"vertices": [[1e200, 1e200, 1e200], [0, 0, 1], [0, 1, 1]], "faces": [[0, 1, 2]]},
        {"vertices": [[1e200, 0, 1]], "weights": [1.0]},
    ):
        status, answer = call("POST", f"{server}/sessions/{session}/compare", token=ALPHA, body=body)
        assert status == 422 and "vertices" in answer["detail"], (status, answer)
    status, answer = call(
        "POST", f"{server}/sessions/{session}/compare", token=ALPHA, body={"vertices": [[0, 0, 1]], "weights": [1e300]}
    )
    assert status == 422 and "weights" in answer["detail"], (status, answer)


def raw_status(base: str, method: str, path: str, headers: dict[str, str]) -> int:
    """The status of a request sent with exactly ``headers`` (Host included), over http.client."""
    import http.client
    from urllib.parse import urlsplit

    parts = urlsplit(base)
    connection = http.client.HTTPConnection(parts.hostname or "", parts.port, timeout=30)
    try:
        connection.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for name, value in {"Content-Length": "0", **headers}.items():
            connection.putheader(name, value)
        connection.endheaders()
        response = connection.getresponse()
        response.read()
        return response.status
    finally:
        connection.close()


def test_without_tokens_only_this_machine_and_its_pages_are_served(tmp_path: Any) -> None:
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from service.api import create_app
    from service.settings import ServerSettings, Settings

    for host in ("0.0.0.0", "192.168.1.10", "scanner.example"):  # the app refuses, whatever started it
        with pytest.raises(ValueError, match="SCANFUSE_TOKENS"):
            create_app(Settings(data_dir=None, tokens="", server=ServerSettings(host=host)))
    create_app(Settings(data_dir=None, tokens="", server=ServerSettings(host="::1")))
    env = {"SCANFUSE_TOKENS": "", "SCANFUSE_DATA_DIR": str(tmp_path / "data")}
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (_, base):
        port = base.rsplit(":", 1)[1]
        for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", "localhost"):
            assert raw_status(base, "GET", "/sessions", {"Host": host}) == 200, host
        for host in (f"rebound.example:{port}", "rebound.example", f"127.0.0.1.nip.io:{port}", ""):
            assert raw_status(base, "GET", "/sessions", {"Host": host}) == 403, host  # DNS rebinding
        loopback = {"Host": f"127.0.0.1:{port}"}
        assert raw_status(base, "POST", "/sessions/x/stop", {**loopback, "Origin": f"http://localhost:{port}"}) == 404
        for origin in ("http://evil.example", "null", f"http://127.0.0.1.evil.example:{port}"):
            assert raw_status(base, "POST", "/sessions/x/stop", {**loopback, "Origin": origin}) == 403, origin
        assert raw_status(base, "GET", "/sessions", {**loopback, "Origin": "http://evil.example"}) == 200  # reads: CORS
        status, created = call("POST", f"{base}/sessions", body={"source": {"kind": "push"}})
        assert status == 201, created
        live = f"{base.replace('http', 'ws')}/sessions/{created['id']}/live"
        with connect(live, open_timeout=10, origin=f"http://127.0.0.1:{port}") as ws:  # type: ignore[arg-type]
            assert json.loads(ws.recv(timeout=10))["type"] == "hello"
        with pytest.raises(InvalidStatus) as refused:
            connect(live, open_timeout=10, origin="http://evil.example")  # type: ignore[arg-type]
        assert refused.value.response.status_code == 403


def test_quotas_per_station_and_job_costs_are_refused_with_a_4xx_naming_the_limit(tmp_path: Any) -> None:
    env = {
        "SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}",
        "SCANFUSE_DATA_DIR": str(tmp_path / "data"),
        "SCANFUSE_SERVER__SESSIONS_PER_STATION": "3",
    }
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (_, base):
        status, answer = call("POST", f"{base}/sessions", token=ALPHA, body={"voxel_size_m": 0.0005})
        assert status == 422 and "SCANFUSE_SERVER__MIN_VOXEL_SIZE_M" in answer["detail"], answer
        synthetic = {"source": {"kind": "synthetic", "scene": "sphere", "frames": 4}}
        ids = [call("POST", f"{base}/sessions", token=ALPHA, body=synthetic)[1]["id"]]
        ids += [call("POST", f"{base}/sessions", token=ALPHA, body={})[1]["id"] for _ in range(2)]
        status, answer = call("POST", f"{base}/sessions", token=ALPHA, body={})
        assert status == 429 and "SCANFUSE_SERVER__SESSIONS_PER_STATION" in answer["detail"], answer
        assert call("POST", f"{base}/sessions", token=BETA, body={})[0] == 201  # another station does not notice
        assert call("DELETE", f"{base}/sessions/{ids.pop()}", token=ALPHA)[0] == 204
        assert call("POST", f"{base}/sessions", token=ALPHA, body={})[0] == 201
        sphere = f"{base}/sessions/{ids[0]}"
        deadline = time.monotonic() + 60
        while (info := call("GET", sphere, token=ALPHA)[1])["state"] != "stopped":
            assert time.monotonic() < deadline, info
            time.sleep(0.2)
        cells = info["cells"]
        status, answer = call("POST", f"{sphere}/resample", token=ALPHA, body={"target": 4 * cells + 1})
        assert status == 422 and "SCANFUSE_SERVER__RESAMPLE_GROWTH" in answer["detail"], answer
        assert call("POST", f"{sphere}/resample", token=ALPHA, body={"target": 2 * cells})[0] == 202
        status, answer = call("POST", f"{sphere}/reconstruct", token=ALPHA, body={"resolution": 512})
        assert status == 422 and "SCANFUSE_SERVER__MAX_RECONSTRUCT_RESOLUTION" in answer["detail"], answer
        # 3,000 faces a metre wide: 64^2 samples each, 12 M in all (770 MB measured); a 33 KB body
        rng = np.random.default_rng(0)
        vertices = rng.uniform(-1, 1, size=(3000, 3)).round(3).tolist()
        faces = [[i, (i + 1) % 3000, (i + 2) % 3000] for i in range(3000)]
        status, answer = call("POST", f"{sphere}/compare", token=ALPHA, body={"vertices": vertices, "faces": faces})
        assert status == 422 and "SCANFUSE_SERVER__MAX_COMPARE_SAMPLES" in answer["detail"], answer
        small = {"vertices": [[0, 0, 1], [0.01, 0, 1], [0, 0.01, 1]], "faces": [[0, 1, 2]]}
        assert call("POST", f"{sphere}/compare", token=ALPHA, body=small)[0] == 202


def test_unstamped_frames_get_the_servers_receive_time_increasing_and_never_repeated(tmp_path: Any) -> None:
    env = {"SCANFUSE_TOKENS": f"alpha={ALPHA}", "SCANFUSE_DATA_DIR": str(tmp_path / "data")}
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:4]
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (_, base):
        status, created = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
        before = time.time()
        for i, frame in enumerate(frames):  # as fast as they go: several may arrive within one clock tick
            query = "&".join(p for p in frame_query(frame).split("&") if not p.startswith("timestamp="))
            query += "&timestamp=5.0" if i == 2 else ""  # a station's own stamp is kept
            url = f"{base}/sessions/{created['id']}/frames?{query}"
            status, answer = call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")
            assert status == 202, answer
        after = time.time()
        lines = (tmp_path / "data" / "sessions" / created["id"] / "frames.jsonl").read_text().splitlines()
    stamps = [json.loads(line)["timestamp"] for line in lines]
    assert len(stamps) == 4 and stamps[2] == 5.0, stamps
    received = [stamps[0], stamps[1], stamps[3]]
    assert all(before - 1 <= t <= after + 1 for t in received), (before, received, after)
    assert received == sorted(received) and len(set(received)) == 3, received


VIEWERS = """
import json, sys, threading, time, urllib.request
url, token, stop_file, count = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
errors, downloads = [], []

def view():
    while True:
        try:
            request = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
            with urllib.request.urlopen(request, timeout=60) as response:
                downloads.append(len(response.read()))
        except OSError as exc:
            errors.append(repr(exc))
        try:
            open(stop_file).close()
            return
        except FileNotFoundError:
            pass

threads = [threading.Thread(target=view) for _ in range(count)]
for thread in threads:
    thread.start()
for thread in threads:
    thread.join()
print(json.dumps({"errors": errors, "downloads": len(downloads)}))
"""


def test_slow_cloud_downloads_do_not_starve_health_or_pushes(
    server: str, pushed: tuple[str, list[Any]], tmp_path: Path
) -> None:
    session, frames = pushed
    cloud = f"{server}/sessions/{session}/cloud?format=json&max_points=5000000"
    start = time.perf_counter()
    assert call("GET", cloud, token=ALPHA)[0] == 200
    one = time.perf_counter() - start
    # the viewers are other machines: in a process of their own, so that their reading does not compete with
    # this one's timing of /health and pushes for its GIL
    stop_file = tmp_path / "stop"
    viewers = subprocess.Popen(
        [sys.executable, "-c", VIEWERS, cloud, ALPHA, str(stop_file), "48"],  # more than the sync routes' 40 threads
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(max(1.0, 2 * one))  # every thread of the shared pool busy
        health, push = [], []
        for frame in frames[:2]:
            start = time.perf_counter()
            assert call("GET", f"{server}/health")[0] == 200
            health.append(time.perf_counter() - start)
            url = f"{server}/sessions/{session}/frames?{frame_query(frame)}"
            start = time.perf_counter()
            status, answer = call("POST", url, token=ALPHA, body=png16(frame.depth), content_type="image/png")
            assert status in (202, 429), answer  # admitted or shed, but answered
            push.append(time.perf_counter() - start)
    finally:
        stop_file.touch()
        output, _ = viewers.communicate(timeout=180)
    viewed = json.loads(output)
    assert viewed["errors"] == [] and viewed["downloads"] >= 48
    assert max(health) < 5.0, (health, one)  # 12-19 s before, on 2 shared cores; ~0.5-3 s now
    assert max(push) < 20.0, (push, one)  # before: over 60 s (timed out); 0.5-9 s now, on loaded shared cores
