"""Per-session and per-station quotas and bounded endless sources (issue 15, items 3 and 5), against a real server.

Each refusal is a 4xx naming its setting, and the other station (beta) never notices. Before these quotas a
session took frames whatever its cloud or its station's disk use, and a looping recording or an OAK that never
comes back ran for ever, on every boot.
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ingest import open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from tests.utils.server import ALPHA, BETA, call, frame_query, png16, server_process

RECORDING = sample_path(DEFAULT_RECORDING)


def _frames(count: int) -> list[Any]:
    return list(open_source("recording", path=RECORDING))[:count]


def _push(base: str, session: str, frame: Any, token: str = ALPHA) -> tuple[int, Any]:
    url = f"{base}/sessions/{session}/frames?{frame_query(frame)}"
    return call("POST", url, token=token, body=png16(frame.depth), content_type="image/png")


def _new_push_session(base: str, token: str = ALPHA) -> str:
    status, created = call("POST", f"{base}/sessions", token=token, body={"source": {"kind": "push"}})
    assert status == 201, created
    return str(created["id"])


def _until(base: str, session: str, done: Any, timeout_s: float = 120.0, token: str = ALPHA) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while not done(info := call("GET", f"{base}/sessions/{session}", token=token)[1]):
        assert time.monotonic() < deadline, info
        time.sleep(0.2)
    return dict(info)


def _env(tmp_path: Path, **server: str) -> dict[str, str]:
    env = {"SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}", "SCANFUSE_DATA_DIR": str(tmp_path / "data")}
    env.update({f"SCANFUSE_SERVER__{name.upper()}": value for name, value in server.items()})
    return env


def test_a_full_session_and_an_oversized_frame_are_refused_with_403_naming_the_setting(tmp_path: Path) -> None:
    frames = _frames(2)
    env = _env(tmp_path, max_cells_per_session="1000", station_queued_frame_bytes=str(32 * 2**20))
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (_, base):
        full = _new_push_session(base)
        assert _push(base, full, frames[0])[0] == 202
        info = _until(base, full, lambda i: i["frames_integrated"] == 1)
        assert info["cells"] > 1000, info  # one real frame fills more than the limit
        status, answer = _push(base, full, frames[1])
        assert status == 403 and "SCANFUSE_SERVER__MAX_CELLS_PER_SESSION" in answer["detail"], answer
        assert call("GET", f"{base}/sessions/{full}", token=ALPHA)[1]["frames_received"] == 1  # nothing counted
        assert _push(base, _new_push_session(base), frames[1])[0] == 202  # the limit is the session's
        assert _push(base, _new_push_session(base, BETA), frames[1], BETA)[0] == 202
        # an all-zero 4096 x 4096 PNG is 33 KB on the wire and 64 MiB decoded: over the station's 32 MiB share
        buffer = io.BytesIO()
        Image.fromarray(np.zeros((4096, 4096), np.uint16)).save(buffer, format="PNG")
        url = f"{base}/sessions/{_new_push_session(base)}/frames?fx=3000&fy=3000&cx=2048&cy=2048&depth_scale=1000"
        status, answer = call("POST", url, token=ALPHA, body=buffer.getvalue(), content_type="image/png")
        assert status == 403 and "SCANFUSE_SERVER__STATION_QUEUED_FRAME_BYTES" in answer["detail"], answer
        assert str(64 * 2**20) in answer["detail"], answer


def _folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def test_a_stations_disk_share_is_counted_over_its_sessions_and_freed_by_deleting_one(tmp_path: Path) -> None:
    frames = _frames(12)
    share = 2**20
    env = _env(tmp_path, station_disk_bytes=str(share))
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (_, base):
        first = _new_push_session(base)
        pushed, status, answer = 0, 202, None
        while status == 202:
            assert pushed < len(frames), "the share was never reached"
            status, answer = _push(base, first, frames[pushed])
            pushed += status == 202
        assert status == 403 and "SCANFUSE_SERVER__STATION_DISK_BYTES" in answer["detail"], answer
        info = _until(base, first, lambda i: i["frames_integrated"] == pushed)
        folder = tmp_path / "data" / "sessions" / first
        assert info["disk_bytes"] >= share and abs(info["disk_bytes"] - _folder_bytes(folder)) <= 1024, info
        second = _new_push_session(base)  # the share is the station's, not the session's
        status, answer = _push(base, second, frames[0])
        assert status == 403 and "SCANFUSE_SERVER__STATION_DISK_BYTES" in answer["detail"], answer
        assert _push(base, _new_push_session(base, BETA), frames[0], BETA)[0] == 202  # beta never notices
        assert call("DELETE", f"{base}/sessions/{first}", token=ALPHA)[0] == 204
        assert _push(base, second, frames[0])[0] == 202


def test_a_looping_recording_stops_after_its_passes_and_a_restart_does_not_run_it_again(tmp_path: Path) -> None:
    per_pass = len(_frames(10_000))
    env = {**_env(tmp_path, max_source_passes="2"), "SCANFUSE_INGEST__STRIDE": "4"}  # a quarter of the rows: quick
    body = {"source": {"kind": "recording", "path": str(RECORDING), "loop": True}}
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (_, base):
        status, created = call("POST", f"{base}/sessions", token=ALPHA, body=body)
        assert status == 201, created
        session = created["id"]
        info = _until(base, session, lambda i: i["state"] != "running", timeout_s=300)
    assert info["state"] == "stopped" and info["frames_received"] == 2 * per_pass, info
    assert (info["passes"], info["max_passes"]) == (2, 2), info
    saved = json.loads((tmp_path / "data" / "sessions" / session / "session.json").read_text())
    assert (saved["state"], saved["passes"], saved["frames_read"]) == ("stopped", 2, 2 * per_pass)
    with server_process(tmp_path / "again.log", env, "--no-default-session") as (_, base):  # not restarted
        back = _until(base, session, lambda i: i["state"] == "stopped" and i["frames_integrated"] == 2 * per_pass)
        time.sleep(1.0)
        later = call("GET", f"{base}/sessions/{session}", token=ALPHA)[1]
    assert (back["cells"], later["frames_received"], later["passes"]) == (info["cells"], 2 * per_pass, 2), later


def test_a_camera_that_never_comes_back_fails_after_the_timeout_and_stays_failed(tmp_path: Path) -> None:
    """The real DepthAI looks for a device id that no machine has: every attempt finds nothing."""
    env = _env(tmp_path, reconnect_timeout_s="4")
    body = {"source": {"kind": "oak", "device_id": "18443010D1AB2C3D00"}}
    with server_process(tmp_path / "serve.log", env, "--no-default-session") as (_, base):
        started = time.time()
        session = call("POST", f"{base}/sessions", token=ALPHA, body=body)[1]["id"]
        waiting = _until(base, session, lambda i: i["state"] == "reconnecting" and i["reconnect"], timeout_s=60)
        gives_up = waiting["reconnect"]["gives_up_at"]
        assert started - 1 <= waiting["reconnect"]["since"] <= gives_up - 4 + 0.01, waiting
        failed = _until(base, session, lambda i: i["state"] != "reconnecting", timeout_s=60)
        ended = time.time()
    assert failed["state"] == "failed" and "SCANFUSE_SERVER__RECONNECT_TIMEOUT_S" in failed["error"], failed
    assert failed["reconnect"] is None and gives_up - 1 <= ended, (failed, ended)
    with server_process(tmp_path / "again.log", env, "--no-default-session") as (_, base):
        time.sleep(2.0)  # a restart does not bring it back reconnecting
        back = call("GET", f"{base}/sessions/{session}", token=ALPHA)[1]
    assert back["state"] == "failed" and back["error"] == failed["error"], back
