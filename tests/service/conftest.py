"""The service tests' shared fixture: one real server for a test module."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.utils.server import ALPHA, BETA, running_server


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    env = {
        "SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}",
        "SCANFUSE_SERVER__MAX_FRAME_BYTES": "2000000",
        "SCANFUSE_DATA_DIR": str(tmp_path_factory.mktemp("data")),
    }
    with running_server(tmp_path_factory.mktemp("server") / "serve.log", env, "--no-default-session") as base:
        yield base
