"""`scanfuse resample` and `scanfuse reconstruct` through the installed console script, on real scans."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import fusion
from fusion.reconstruction import distance_to_mesh
from ingest.ply import read_cloud_ply, read_ply_mesh, read_ply_points
from ingest.sample_data import sample_path

pytestmark = pytest.mark.timeout(200)
BUNNY = sample_path("bunny/bun000-every20th.ply")


def scanfuse(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    environment = {**os.environ, **(env or {})}
    return subprocess.run([script, *args], capture_output=True, text=True, timeout=180, check=False, env=environment)


def _watertight(faces: np.ndarray) -> bool:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def test_resample_down_keeps_a_subset_of_the_scan_with_its_confidence(tmp_path: Path) -> None:
    out = tmp_path / "down.ply"
    run = scanfuse("resample", str(BUNNY), str(out), "--target", "700")
    assert run.returncode == 0, run.stderr
    assert "2013 -> 700 points" in run.stdout and "100%" in run.stderr  # progress on stderr
    lines = run.stderr.splitlines()  # off a terminal the bar is plain lines, the last one at 100%
    assert "\r" not in run.stderr and any(line.startswith("scanfuse resample: 100% (") for line in lines)
    cloud = read_cloud_ply(out)
    scan = read_ply_points(BUNNY)
    assert len(cloud) == 700
    assert cKDTree(scan).query(cloud.points)[0].max() < 1e-6  # every point is an input point (float32 file)
    fits = fusion.analyze(cloud.points, scale=1.5)
    assert cloud.confidence is not None
    np.testing.assert_allclose(cloud.confidence, fits.confidence, atol=1e-3)
    assert cloud.normals is not None and np.allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-5)


def test_resample_takes_its_default_scale_from_the_settings(tmp_path: Path) -> None:
    out = tmp_path / "down.ply"
    run = scanfuse("resample", str(BUNNY), str(out), "--target", "700", env={"SCANFUSE_ANALYSIS__SCALE": "2.5"})
    assert run.returncode == 0, run.stderr
    cloud = read_cloud_ply(out)
    assert cloud.confidence is not None
    np.testing.assert_allclose(cloud.confidence, fusion.analyze(cloud.points, scale=2.5).confidence, atol=1e-3)
    assert np.abs(cloud.confidence - fusion.analyze(cloud.points, scale=1.5).confidence).max() > 0.01


def test_resample_up_adds_points_on_the_surface(tmp_path: Path) -> None:
    out = tmp_path / "up.ply"
    run = scanfuse("resample", str(BUNNY), str(out), "--target", "3000")
    assert run.returncode == 0, run.stderr
    cloud = read_cloud_ply(out)
    scan = read_ply_points(BUNNY)
    assert len(cloud) == 3000
    spacing = float(np.median(fusion.analyze(scan).spacing))
    gap = cKDTree(scan).query(cloud.points)[0]
    assert (gap > 1e-6).sum() == 3000 - len(scan)  # the input points are all still there
    new = gap[gap > 1e-6]
    assert np.median(new) < spacing and new.max() < 3 * spacing  # between neighbouring samples


def test_reconstruct_writes_a_watertight_mesh_of_the_scan(tmp_path: Path) -> None:
    out = tmp_path / "bunny.ply"
    run = scanfuse("reconstruct", str(BUNNY), str(out), "--resolution", "48")
    assert run.returncode == 0, run.stderr
    assert "watertight" in run.stdout and "100%" in run.stderr
    vertices, faces = read_ply_mesh(out)
    assert len(faces) > 1000 and _watertight(faces)
    scan = read_ply_points(BUNNY)
    voxel = 1.1 * float((scan.max(axis=0) - scan.min(axis=0)).max()) / 48
    assert np.median(distance_to_mesh(scan, vertices, faces)) < 0.5 * voxel


@pytest.mark.shared_data
def test_reconstruct_a_full_real_scan_close_to_bun_zipper(shared_data: Path, tmp_path: Path) -> None:
    folder = shared_data / "stanford-bunny-scans"
    out = tmp_path / "bun000-mesh.ply"
    run = scanfuse("reconstruct", str(folder / "data" / "bun000.ply"), str(out), "--resolution", "48")
    assert run.returncode == 0, run.stderr
    vertices, faces = read_ply_mesh(out)
    assert _watertight(faces)
    zipper, _ = read_ply_mesh(folder / "reconstruction" / "bun_zipper.ply")
    scan = read_ply_points(folder / "data" / "bun000.ply")  # bun000's pose is the identity
    seen = cKDTree(scan).query(zipper)[0] < 0.001  # zipper vertices the scan saw
    error = distance_to_mesh(zipper[seen][::10], vertices, faces)
    assert np.median(error) < 0.0015  # voxel ~3.6 mm


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["resample", "/nonexistent/in.ply", "OUT", "--target", "100"], 1, "/nonexistent/in.ply: cannot read"),
        (["resample", str(BUNNY), "OUT", "--target", "0"], 2, "--target must be a positive number"),
        (["resample", str(BUNNY), "OUT"], 2, "give --target N"),
        (["resample", str(BUNNY), "OUT", "--max-variation", "0.5"], 2, "--max-variation must lie in (0, 1/3]"),
        (["resample", str(BUNNY), "OUT", "--target", "5"], 1, "target must be at least k + 1 = 9"),
        (["reconstruct", "/nonexistent/in.ply", "OUT"], 1, "/nonexistent/in.ply: cannot read"),
        (["reconstruct", str(BUNNY), "OUT", "--resolution", "2"], 2, "--resolution must lie in 8..1024"),
        (["reconstruct", str(BUNNY), "OUT", "--scale", "0"], 2, "--scale must be positive"),
    ],
)
def test_bad_input_is_named(args: list[str], code: int, message: str, tmp_path: Path) -> None:
    run = scanfuse(*[str(tmp_path / "out.ply") if a == "OUT" else a for a in args])
    assert run.returncode == code, (run.stdout, run.stderr)
    assert message in run.stderr
    assert not (tmp_path / "out.ply").exists()


def test_not_a_ply_file_is_named(tmp_path: Path) -> None:
    bogus = tmp_path / "bogus.ply"
    bogus.write_text("hello\n")
    run = scanfuse("reconstruct", str(bogus), str(tmp_path / "out.ply"))
    assert run.returncode == 1 and "not a PLY file" in run.stderr
