"""A real ``scanfuse serve`` for the HTTP benchmarks: a free loopback port, its own data folder, gone afterwards."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager

STARTUP_S = 60.0


@contextmanager
def scanfuse_server(env: dict[str, str], *, name: str) -> Iterator[str]:
    """Run ``scanfuse serve`` with ``env`` added to the environment; yields its base URL once /health answers.

    The data folder (SCANFUSE_DATA_DIR) is a fresh temporary one, removed with the server. Exits naming the
    benchmark ``name`` when the server is not up within a minute.
    """
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    base = f"http://127.0.0.1:{port}"
    data = tempfile.mkdtemp(prefix=f"scanfuse-{name}-")
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable)) or "scanfuse"
    server = subprocess.Popen(
        [script, "serve", "--port", str(port), "--no-default-session"],
        env={**os.environ, "SCANFUSE_DATA_DIR": data, **env},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + STARTUP_S
        while True:
            try:
                with urllib.request.urlopen(f"{base}/health", timeout=2):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    sys.exit(f"{name}: the server did not come up")
                time.sleep(0.2)
        yield base
    finally:
        server.terminate()
        server.wait(timeout=30)
        shutil.rmtree(data, ignore_errors=True)
