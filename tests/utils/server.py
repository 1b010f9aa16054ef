"""A real `scanfuse serve` on a loopback port, and the requests the service tests send it."""

from __future__ import annotations

import io
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ingest import DepthFrame, StructuredLightNoise
from ingest.images import depth_units_to_metres

ALPHA, BETA = "alpha-token-0001", "beta-token-0002"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def running_server(log_path: Path, env: dict[str, str], *args: str) -> Iterator[str]:
    """A real `scanfuse serve --port <free port> *args` with ``env`` added to the environment, from when /health
    answers until the block ends; yields its base URL. Its output goes to ``log_path``."""
    with server_process(log_path, env, *args) as (_, base):
        yield base


@contextmanager
def server_process(log_path: Path, env: dict[str, str], *args: str) -> Iterator[tuple[subprocess.Popen[bytes], str]]:
    """:func:`running_server`, yielding the process too (its pid, to watch its memory)."""
    port = free_port()
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    with log_path.open("w") as log:
        command = [script, "serve", "--port", str(port), *args]
        process = subprocess.Popen(command, env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT)
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                if call("GET", f"{base}/health")[0] == 200:
                    break
            except OSError:
                pass
            if process.poll() is not None or time.monotonic() > deadline:
                process.kill()
                raise RuntimeError(f"scanfuse serve did not come up: {log_path.read_text()}")
            time.sleep(0.2)
        try:
            yield process, base
        finally:
            stop(process)


def call(
    method: str,
    url: str,
    *,
    token: str | None = None,
    body: bytes | dict[str, Any] | None = None,
    content_type: str | None = None,
) -> tuple[int, Any]:
    headers = {}
    data = None
    if isinstance(body, dict):
        data, headers["Content-Type"] = json.dumps(body).encode(), "application/json"
    elif body is not None:
        data = body
    if content_type is not None:
        headers["Content-Type"] = content_type
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    request = urllib.request.Request(url, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=60) as response:
            raw = response.read()
            status = response.status
    except urllib.error.HTTPError as error:
        raw, status = error.read(), error.code
    try:
        return status, json.loads(raw) if raw else None
    except (json.JSONDecodeError, UnicodeDecodeError):
        return status, raw


def png16(depth_m: np.ndarray) -> bytes:
    raw = np.where(np.isfinite(depth_m), np.round(depth_m * 1000), 65535).astype(np.uint16)
    buffer = io.BytesIO()
    Image.fromarray(raw).save(buffer, format="PNG")
    return buffer.getvalue()


def frame_query(frame: Any, **extra: str) -> str:
    K = frame.K
    pose = ",".join(f"{v:.9g}" for v in frame.pose.ravel())
    query = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "depth_scale": 1000, "pose": pose}
    query.update({"timestamp": frame.timestamp, "seq": frame.seq, **extra})
    return "&".join(f"{k}={v}" for k, v in query.items())


def png_header(frame: Any, **extra: Any) -> dict[str, Any]:
    """A ``WS /sessions/{id}/ingest`` header for ``png16(frame.depth)``: the frame's intrinsics, pose, stamps."""
    K = frame.K
    return {
        "content_type": "image/png",
        "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "depth_scale": 1000,
        "pose": [float(f"{v:.9g}") for v in frame.pose.ravel()],
        "timestamp": frame.timestamp, "seq": frame.seq, **extra,
    }  # fmt: skip


def stream_message(header: dict[str, Any], body: bytes) -> bytes:
    """One stream message: the header's length (4 bytes, big-endian), the JSON header, the frame's bytes."""
    encoded = json.dumps(header).encode()
    return struct.pack(">I", len(encoded)) + encoded + body


def launch_server(data_dir: Path, port: int, log: Any, *, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    """`scanfuse serve` on ``port`` over ``data_dir``, not yet answering (see ``wait_until_up``)."""
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    full_env = {
        **os.environ,
        "SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}",
        "SCANFUSE_DATA_DIR": str(data_dir),
        "SCANFUSE_SERVER__QUEUE_SIZE": "64",
        # these servers' tests compare clouds with frames fused at the session's stride; shedding (a coarser one
        # under load) has its own tests (test_load_shedding, test_stream_ingest)
        "SCANFUSE_SERVER__MAX_SHED_STRIDE": "1",
        **(env or {}),
    }
    return subprocess.Popen(
        [script, "serve", "--port", str(port), "--no-default-session"],
        env=full_env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )


def wait_until_up(process: subprocess.Popen[bytes], port: int, timeout_s: float = 60.0) -> None:
    """Return once /health answers; kill the server and raise if it exits or does not come up in time."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and process.poll() is None:
        try:
            if call("GET", f"http://127.0.0.1:{port}/health")[0] == 200:
                return
        except OSError:
            time.sleep(0.1)
    process.kill()
    raise RuntimeError("scanfuse serve did not come up")


def start_server(data_dir: Path, port: int, log: Any, **options: Any) -> subprocess.Popen[bytes]:
    process = launch_server(data_dir, port, log, **options)
    wait_until_up(process, port)
    return process


def as_the_server_sees_it(frame: DepthFrame) -> DepthFrame:
    """The frame the push route builds from our PNG and query (pose through its text form)."""
    query = dict(item.split("=", 1) for item in frame_query(frame).split("&"))
    pose = np.array([float(v) for v in query["pose"].split(",")]).reshape(4, 4)
    raw = np.where(np.isfinite(frame.depth), np.round(frame.depth * 1000), 65535).astype(np.uint16)
    return DepthFrame(
        depth=depth_units_to_metres(raw, metres_per_unit=1.0 / 1000.0), K=frame.K, pose=pose,
        timestamp=frame.timestamp, seq=frame.seq, sensor_id="x", noise=StructuredLightNoise(),
    )  # fmt: skip


def stop(process: subprocess.Popen[bytes], timeout_s: float = 60.0) -> None:
    """SIGTERM, then SIGKILL if the server has not stopped within ``timeout_s`` (a loaded machine can take long to
    end running jobs); always reaped."""
    process.terminate()
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
