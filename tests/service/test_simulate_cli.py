"""``scanfuse simulate``: the simulated station's loop through a real server, and through one of its own."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from tests.utils.server import ALPHA

pytestmark = pytest.mark.timeout(600)


def scanfuse(*args: str) -> subprocess.CompletedProcess[str]:
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    return subprocess.run([script, *args], capture_output=True, text=True, timeout=500, check=False)


@pytest.fixture(scope="module")
def sphere_mesh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("mesh") / "ball.ply"
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=0.08, resolution=40)
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return path


def test_next_views_cover_a_ball_through_the_server(server: str, sphere_mesh: Path, tmp_path: Path) -> None:
    out = tmp_path / "curve.json"
    done = scanfuse("simulate", str(sphere_mesh), "--strategy", "next-views", "--views", "4", "--voxel", "0.004",
                    "--server", server, "--token", ALPHA, "--out", str(out))  # fmt: skip
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stdout.splitlines() if line.startswith("view ")]
    assert [line.split(":")[0] for line in lines] == ["view 1", "view 2", "view 3", "view 4"]
    record = json.loads(out.read_text())
    curve = record["coverage"]
    assert len(curve) == 4 and all(0.0 <= c <= 1.0 for c in curve)
    # one view sees less than half a ball; each next view is planned to see what was not
    assert curve[0] < 0.5 and curve[1] > curve[0] + 0.2 and all(b > a + 0.01 for a, b in itertools.pairwise(curve))
    assert curve[-1] > 0.95
    assert f"{curve[-1]:.3f}" in done.stdout.splitlines()[-1]


def test_random_views_of_a_cluttered_table_through_a_server_of_its_own(sphere_mesh: Path, tmp_path: Path) -> None:
    out = tmp_path / "curve.json"
    done = scanfuse("simulate", str(sphere_mesh), "--strategy", "random", "--views", "2", "--voxel", "0.004",
                    "--table", "--out", str(out))  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "ball-on-table" in done.stdout.splitlines()[0]
    curve = [float(v) for v in done.stdout.splitlines()[-1].split(":")[1].split()]
    assert len(curve) == 2 and 0 < curve[0] <= curve[1] + 0.02
    record = json.loads(out.read_text())
    assert record["table"] is True and record["box"] is False and record["coverage"] == pytest.approx(curve, abs=1e-3)


def test_a_missing_mesh_or_bad_views_are_refused(tmp_path: Path) -> None:
    done = scanfuse("simulate", str(tmp_path / "nothing.ply"))
    assert done.returncode == 2 and "does not exist" in done.stderr
    done = scanfuse("simulate", str(tmp_path / "nothing.ply"), "--views", "0")
    assert done.returncode == 2 and "--views" in done.stderr
    done = scanfuse("simulate", str(tmp_path / "nothing.ply"), "--box", "--table")
    assert done.returncode == 2 and "not allowed with argument --box" in done.stderr
    np.testing.assert_equal(list(tmp_path.iterdir()), [])
