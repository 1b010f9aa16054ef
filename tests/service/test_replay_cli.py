"""`scanfuse replay` and `scanfuse merge` end to end, through the console script, on real and synthetic data."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ingest import frame_to_points, open_source
from ingest.ply import read_cloud_ply, write_ply_points
from ingest.sample_data import DEFAULT_RECORDING, sample_path

pytestmark = pytest.mark.timeout(300)


def scanfuse(*args: str) -> subprocess.CompletedProcess[str]:
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    return subprocess.run([script, *args], capture_output=True, text=True, timeout=280, check=False)


def test_replay_writes_the_cloud_the_regions_and_a_summary(tmp_path: Path) -> None:
    result = scanfuse("replay", "--frames", "4", "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    assert "4/4 frames" in result.stderr  # the progress bar
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    frames = list(open_source("recording", path=sample_path(DEFAULT_RECORDING)))[:4]
    expected_points = sum(len(frame_to_points(f, min_depth_m=0.1, max_depth_m=8.0)) for f in frames)
    assert summary["frames"] == 4 and summary["frames_rejected"] == 0
    assert summary["points"] == expected_points == summary["observations"]
    assert 0 < summary["mean_confidence"] < 1 and summary["seconds"] > 0
    cloud = read_cloud_ply(tmp_path / "out" / "cloud.ply")
    assert len(cloud.points) == summary["cells"]
    assert cloud.count is not None and int(cloud.count.sum()) == expected_points
    assert cloud.confidence is not None  # the deciles reported are those of the cloud written
    np.testing.assert_allclose(summary["confidence_deciles"], np.quantile(cloud.confidence, np.linspace(0, 1, 11)),
                               atol=1e-3)  # fmt: skip
    assert f"10/50/90 %: {summary['confidence_deciles'][1]:.2f}" in result.stdout
    assert cloud.covariances is not None and np.linalg.eigvalsh(cloud.covariances).min() >= 0
    regions = json.loads((tmp_path / "out" / "regions.json").read_text())
    assert len(regions) == summary["regions"]
    for region in regions[:5]:
        assert region["kind"] in ("uncertain", "sparse")
        position, target = np.array(region["next_view"]["position"]), np.array(region["next_view"]["target"])
        assert np.allclose(target, region["centroid"])
        assert np.linalg.norm(position - target) == pytest.approx(0.5, abs=1e-5)
    assert [r["gain"] for r in regions] == sorted((r["gain"] for r in regions), reverse=True)


def test_replay_without_poses_tracks_the_camera_and_shows_the_tracking_state(tmp_path: Path) -> None:
    result = scanfuse("replay", "--no-poses", "--frames", "12", "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    assert "12/12 frames, 0 rejected, tracking" in result.stderr  # the progress line
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    tracking = summary["tracking"]
    assert tracking["state"] == "tracking" and tracking["fused"] == 12 == tracking["frames"]
    # the poses found against the recorded ones, dropped before fusing: frames 0-11 move 1.5 cm in all
    assert tracking["error_vs_recorded_m"]["max"] < 0.01
    assert "tracking: tracking, 12 of 12 frames fused; vs the recorded poses: rms" in result.stdout


def test_replay_names_a_missing_source(tmp_path: Path) -> None:
    result = scanfuse("replay", str(tmp_path / "nothing"), "--out", str(tmp_path / "out"))
    assert result.returncode == 1 and "nothing" in result.stderr
    assert not (tmp_path / "out").exists()


def test_merge_weights_a_noisy_scan_down(tmp_path: Path, rng: np.random.Generator) -> None:
    """Two scans of the plane z = 5 mm: one precise everywhere, one with a biased noisy half."""
    from ingest.ply import write_cloud_ply

    paths = []
    for name, noisy in (("a", False), ("b", True)):
        xy = rng.uniform(-0.1, 0.1, (20_000, 2))
        z = np.full(len(xy), 0.005) + 0.0003 * rng.standard_normal(len(xy))
        sigma = np.full(len(xy), 0.0003)
        if noisy:
            bad = xy[:, 0] > 0
            z[bad] += 0.002 + 0.002 * rng.standard_normal(int(bad.sum()))
            sigma[bad] = 0.003
        cov = sigma[:, None, None] ** 2 * np.eye(3)
        path = tmp_path / f"{name}.ply"
        points = np.column_stack([xy, z])
        normals = np.tile([0.0, 0.0, 1.0], (len(xy), 1))
        ones = np.ones(len(xy))
        write_cloud_ply(path, points, normals=normals, confidence=ones, fidelity=ones, count=ones, covariances=cov)
        paths.append(str(path))
    errors = {}
    for flag in ([], ["--no-fidelity"]):
        out = tmp_path / f"merged{len(flag)}.ply"
        result = scanfuse("merge", *paths, "--out", str(out), *flag)
        assert result.returncode == 0, result.stderr
        merged = read_cloud_ply(out)
        right = merged.points[:, 0] > 0.02
        errors[bool(flag)] = float(np.median(np.abs(merged.points[right, 2] - 0.005)))
    assert errors[False] < 0.3 * errors[True]  # fidelity weights keep the biased half from dragging the plane

    plain = tmp_path / "plain.ply"
    write_ply_points(plain, np.column_stack([rng.uniform(0, 0.1, (500, 2)), np.zeros(500)]))
    refused = scanfuse("merge", str(plain), "--out", str(tmp_path / "m.ply"))
    assert refused.returncode == 1 and "plain.ply" in refused.stderr and "--sigma-mm" in refused.stderr
    accepted = scanfuse("merge", str(plain), "--out", str(tmp_path / "m.ply"), "--sigma-mm", "0.5")
    assert accepted.returncode == 0, accepted.stderr
