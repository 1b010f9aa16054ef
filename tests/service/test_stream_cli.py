"""`scanfuse stream`, the station client, against a real server: the shipped recording pushed over the ingest
stream and by POST, the server killed and restarted mid-stream or refusing frames with 429, every frame fused
exactly once."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ingest import Frame, frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from tests.utils.server import ALPHA, call, free_port, start_server, stop

pytestmark = pytest.mark.timeout(300)


def stream_command(*args: str) -> list[str]:
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    return [script, "stream", *args]


def status(base: str, session: str) -> dict:  # type: ignore[type-arg]
    code, info = call("GET", f"{base}/sessions/{session}", token=ALPHA)
    assert code == 200, info
    return info  # type: ignore[no-any-return]


def points_of_every_frame_once(frames: list[Frame]) -> int:
    """The points the server fuses from each frame once (its depth range; the test servers fuse at stride 1)."""
    return sum(len(frame_to_points(f, min_depth_m=0.1, max_depth_m=8.0)) for f in frames)


def session_of(client: subprocess.Popen[str]) -> str:
    assert client.stdout is not None
    first = ""
    while not (found := re.search(r"scanfuse stream: session (\w+)", first)):
        first = client.stdout.readline()  # depthai may print a warning first
        assert first, "the client ended before naming its session"
    return found.group(1)


def fused_info(base: str, session: str, frames: int) -> dict:  # type: ignore[type-arg]
    """The session's status once ``frames`` frames are fused or rejected."""
    deadline = time.monotonic() + 120
    while (info := status(base, session))["frames_integrated"] + info["frames_rejected"] < frames:
        assert time.monotonic() < deadline, info
        time.sleep(0.2)
    return info


@pytest.mark.parametrize("transport", ["ws", "post"])
def test_a_stream_resumes_after_the_server_is_killed_and_every_frame_is_fused_once(
    tmp_path: Path, transport: str
) -> None:
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    port, data = free_port(), tmp_path / "data"
    base = f"http://127.0.0.1:{port}"
    with (tmp_path / "serve.log").open("w") as log:
        server = start_server(data, port, log)
        client = subprocess.Popen(
            # a wide window: the most frames in flight when the server is killed (post ignores it)
            stream_command(
                "--server",
                base,
                "--token",
                ALPHA,
                "--reconnect-timeout",
                "120",
                "--transport",
                transport,
                "--window",
                "8",
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            session = session_of(client)
            deadline = time.monotonic() + 60
            while (received := status(base, session)["frames_received"]) < 3:
                assert time.monotonic() < deadline and client.poll() is None
                time.sleep(0.02)
            server.kill()  # kill -9 mid-stream: what was journaled is kept, what was in flight is not
            server.wait()
            assert received < len(frames)
            server = start_server(data, port, log)
            out, err = client.communicate(timeout=240)
            assert client.returncode == 0, err
            assert re.search(rf"done: {len(frames)} frames acknowledged .* [1-9]\d* reconnects", out), out
            assert f"{len(frames)}/{len(frames)} frames" in err  # the progress line
            info = fused_info(base, session, len(frames))
            assert info["frames_received"] == len(frames) and info["frames_rejected"] == 0
            assert info["points"] == points_of_every_frame_once(frames)  # none lost, none sent twice
        finally:
            if client.poll() is None:
                client.kill()
            stop(server)


def test_a_stream_waits_out_429s_and_sends_the_refused_frames_again(tmp_path: Path) -> None:
    """A window of 8 frames on a server whose sessions queue 2: frames are refused with 429, the frames after a
    refused one are taken, the refused ones sent again after their retry_after_s; every frame is fused once."""
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))
    port, data = free_port(), tmp_path / "data"
    base = f"http://127.0.0.1:{port}"
    with (tmp_path / "serve.log").open("w") as log:
        server = start_server(data, port, log, env={"SCANFUSE_SERVER__QUEUE_SIZE": "2"})
        try:
            client = subprocess.Popen(
                stream_command("--server", base, "--token", ALPHA, "--window", "8"),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            session = session_of(client)
            out, err = client.communicate(timeout=240)
            assert client.returncode == 0, err
            found = re.search(
                rf"done: {len(frames)} frames acknowledged .* (\d+) refusals waited out, 0 reconnects", out
            )
            assert found, out
            assert int(found.group(1)) > 0, out
            info = fused_info(base, session, len(frames))
            assert info["frames_received"] == len(frames) and info["frames_rejected"] == 0
            assert info["points"] == points_of_every_frame_once(frames)
        finally:
            stop(server)


def test_a_stream_names_what_the_server_refuses(tmp_path: Path) -> None:
    port, data = free_port(), tmp_path / "data"
    base = f"http://127.0.0.1:{port}"
    with (tmp_path / "serve.log").open("w") as log:
        server = start_server(data, port, log)
        try:
            result = subprocess.run(
                stream_command("--server", base, "--token", "not-a-station-token"),
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert result.returncode == 1 and "cannot create a session: 401" in result.stderr
            result = subprocess.run(
                stream_command("--server", base, "--token", ALPHA, "--session", "nosuchsession"),
                capture_output=True,
                text=True,
                timeout=120,
            )
            assert result.returncode == 1 and "session nosuchsession: 404" in result.stderr
            code, created = call("POST", f"{base}/sessions", token=ALPHA, body={"source": {"kind": "push"}})
            assert code == 201, created
            assert call("POST", f"{base}/sessions/{created['id']}/stop", token=ALPHA)[0] == 200
            for transport in ("ws", "post"):  # a stopped session takes no frames: said, not retried
                result = subprocess.run(
                    stream_command("--server", base, "--token", ALPHA, "--session", created["id"], "--transport",
                                   transport),
                    capture_output=True, text=True, timeout=120,
                )  # fmt: skip
                assert result.returncode == 1 and re.search(r"frame #\d+ refused: 409 .*stopped", result.stderr), (
                    result.stderr
                )
            result = subprocess.run(
                stream_command("--server", "ftp://example", "--token", ALPHA), capture_output=True, text=True,
                timeout=120,
            )  # fmt: skip
            assert result.returncode == 1 and "--server must be an http(s) URL" in result.stderr
            result = subprocess.run(
                stream_command("--server", base, "--token", ALPHA, "--window", "0"), capture_output=True, text=True,
                timeout=120,
            )  # fmt: skip
            assert result.returncode == 1 and "--window must be at least 1, got 0" in result.stderr
        finally:
            stop(server)
