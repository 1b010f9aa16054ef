"""A Python client generated from the served /openapi.json (openapi-python-client, offline) drives a real server:
a push session, a real frame of the shipped recording, its status, regions and cloud, then stop."""

from __future__ import annotations

import importlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from ingest import frame_to_points, open_source
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from tests.utils.server import ALPHA, png16

pytestmark = pytest.mark.timeout(300)

# no formatter hooks (nothing outside the venv is run); image/png is sent as the binary body it is. The ImgFrame
# protobuf form of the same route has no generator support (an unknown media type): the client sends PNGs.
GENERATOR_CONFIG = """\
post_hooks: []
package_name_override: scanfuse_client
content_type_overrides:
  image/png: application/octet-stream
"""


@pytest.fixture(scope="module")
def client_package(server: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """The generated package ``scanfuse_client``, importable while the module's tests run."""
    folder = tmp_path_factory.mktemp("client")
    with urllib.request.urlopen(f"{server}/openapi.json", timeout=60) as response:
        (folder / "openapi.json").write_bytes(response.read())
    (folder / "generator.yaml").write_text(GENERATOR_CONFIG)
    script = shutil.which("openapi-python-client", path=os.path.dirname(sys.executable))
    if script is None:
        pytest.skip("openapi-python-client is a dev dependency (pip install -e '.[dev]')")
    generated = subprocess.run(
        [script, "generate", "--path", str(folder / "openapi.json"), "--output-path", str(folder / "scanfuse_client"),
         "--meta", "none", "--config", str(folder / "generator.yaml")],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert generated.returncode == 0, generated.stdout + generated.stderr
    # every operation but the ImgFrame form is generated; nothing else is skipped with a warning
    warnings = [line for line in generated.stdout.splitlines() if line.startswith("WARNING")]
    assert len(warnings) <= 1 and all("frames" in w for w in warnings), generated.stdout
    sys.path.insert(0, str(folder))
    try:
        yield importlib.import_module("scanfuse_client")
    finally:
        sys.path.remove(str(folder))
        for name in [n for n in sys.modules if n == "scanfuse_client" or n.startswith("scanfuse_client.")]:
            del sys.modules[name]


def wait_for(read: Any, done: Any, timeout_s: float = 120.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while not done(value := read()):
        assert time.monotonic() < deadline, value
        time.sleep(0.2)
    return value


def test_the_generated_client_drives_a_push_session(server: str, client_package: ModuleType) -> None:
    from scanfuse_client import AuthenticatedClient

    frame = next(iter(open_source("recording", path=sample_path(DEFAULT_RECORDING))))
    with AuthenticatedClient(base_url=server, token=ALPHA, timeout=60.0) as client:
        drive_a_push_session(client, frame)


def drive_a_push_session(client: Any, frame: Any) -> None:
    from scanfuse_client.api.cloud import read_cloud
    from scanfuse_client.api.frames import push_frame
    from scanfuse_client.api.regions import read_regions
    from scanfuse_client.api.sessions import create_session, read_session, stop_session
    from scanfuse_client.models import CloudJson, ErrorBody, PushSource, SessionCreate, SessionStatus
    from scanfuse_client.models.read_cloud_format import ReadCloudFormat
    from scanfuse_client.types import File

    created = create_session.sync(client=client, body=SessionCreate(source=PushSource()))
    assert created is not None and len(created.id) == 12, created
    session = created.id

    K = frame.K
    accepted = push_frame.sync(
        session, client=client, body=File(payload=io.BytesIO(png16(frame.depth)), mime_type="image/png"),
        fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), depth_scale=1000.0,
        pose=",".join(f"{v:.17g}" for v in frame.pose.ravel()), timestamp=frame.timestamp, seq=frame.seq,
    )  # fmt: skip
    assert accepted is not None and not isinstance(accepted, ErrorBody), accepted
    assert accepted.accepted is True and accepted.seq == frame.seq

    status = wait_for(
        lambda: read_session.sync(session, client=client),
        lambda s: isinstance(s, SessionStatus) and s.frames_integrated + s.frames_rejected >= 1,
    )
    assert status.frames_integrated == 1 and status.frames_rejected == 0 and status.state.value == "running"
    expected = frame_to_points(frame, min_depth_m=0.1, max_depth_m=8.0).points  # the server's back-projection, here
    assert status.points == len(expected) and status.cells > 1000
    assert 0 < status.mean_confidence < 1 and status.voxel_size_m == pytest.approx(0.01)

    regions = read_regions.sync(session, client=client, limit=10)
    assert isinstance(regions, list) and 0 < len(regions) <= 10, regions
    assert [r.gain for r in regions] == sorted((r.gain for r in regions), reverse=True)
    lower, upper = expected.min(axis=0) - 0.02, expected.max(axis=0) + 0.02
    for region in regions:
        assert np.all(np.array(region.centroid) >= lower) and np.all(np.array(region.centroid) <= upper)

    cloud = read_cloud.sync(session, client=client, format_=ReadCloudFormat.JSON, max_points=5_000_000)
    assert isinstance(cloud, CloudJson), cloud
    assert cloud.cells == status.cells and cloud.step == 1 and len(cloud.positions) == status.cells
    positions = np.array(cloud.positions)
    assert np.all(positions >= lower) and np.all(positions <= upper)  # cells lie where the frame's points are
    assert sum(cloud.count) == len(expected)  # every point fell in one cell
    assert all(0 <= c <= 1 for c in cloud.confidence)

    stopped = stop_session.sync(session, client=client)
    assert isinstance(stopped, SessionStatus) and stopped.state.value in ("stopping", "stopped"), stopped
    final = wait_for(lambda: read_session.sync(session, client=client), lambda s: s.state.value == "stopped")
    assert final.frames_integrated == 1 and final.cells == status.cells

    missing = read_session.sync_detailed("no-such-session", client=client)
    assert missing.status_code == 404 and isinstance(missing.parsed, ErrorBody)
    assert "no session" in missing.parsed.detail and json.loads(missing.content) == {"detail": missing.parsed.detail}
