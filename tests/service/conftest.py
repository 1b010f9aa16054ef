"""The service tests' shared fixtures: one real server for a test module (frames always fused at full resolution,
as the tests' references are), or one that sheds resolution under load as a production server does."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.utils.server import ALPHA, BETA, running_server


def _server(tmp_path_factory: pytest.TempPathFactory, **env: str) -> Iterator[str]:
    env = {
        "SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}",
        "SCANFUSE_SERVER__MAX_FRAME_BYTES": "2000000",
        "SCANFUSE_DATA_DIR": str(tmp_path_factory.mktemp("data")),
        **env,
    }
    with running_server(tmp_path_factory.mktemp("server") / "serve.log", env, "--no-default-session") as base:
        yield base


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    yield from _server(tmp_path_factory, SCANFUSE_SERVER__MAX_SHED_STRIDE="1")


@pytest.fixture(scope="module")
def shedding_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The default settings: a session behind fuses frames at a coarser stride (SCANFUSE_SERVER__MAX_SHED_STRIDE)."""
    yield from _server(tmp_path_factory)
