"""scanfuse batch on real recordings: in this process and on a Dask LocalCluster of 2 worker processes, equal
to ``scanfuse merge`` and to one machine's maps; a worker killed mid-job changes nothing."""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr
from scipy.spatial import cKDTree

from fusion import CloudSnapshot, FusedCloud, cloud_maps
from fusion.reconstruction import fuse_scans
from ingest.ply import read_cloud_ply
from ingest.recording import relocate_recording
from ingest.sample_data import DEFAULT_RECORDING, sample_path
from service.applications import load_scan
from service.batch import (
    TASK_THREADS,
    BatchError,
    InProcess,
    MergeResult,
    batch_maps,
    batch_merge,
    iter_sources,
    open_executor,
    read_cells,
    read_fits,
    read_index,
)
from service.cli import main as scanfuse_main

pytestmark = pytest.mark.timeout(400)
VOXEL = 0.03  # coarse cells keep each real recording a few seconds of work
SIGMA_MM = 0.5
TILE = 32


def rigid(angle: float, shift: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    transform = np.eye(4)
    transform[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    transform[:3, 3] = shift
    return transform


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """The shipped real Kinect recording, two copies of it seen from other poses, and a real bunny scan (PLY)."""
    folder = tmp_path_factory.mktemp("scans")
    recording = sample_path(DEFAULT_RECORDING)
    moved = [
        relocate_recording(recording, folder / f"moved-{i}", rigid(0.05 * i, (0.013 * i, -0.02, 0.007 * i)))
        for i in (1, 2)
    ]
    return [recording, *moved, sample_path("bunny/bun000-every20th.ply")]


@pytest.fixture(scope="module")
def reference(scans: list[Path]) -> CloudSnapshot:
    """What one machine makes of the scans: fuse_scans, as scanfuse merge runs it."""
    return fuse_scans([load_scan(path, voxel=VOXEL, sigma_mm=SIGMA_MM) for path in scans], voxel_size=VOXEL)


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    """2 single-threaded workers with the project's numba cache (compiled by the tests before, or by them)."""
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=logging.ERROR,
            env={TASK_THREADS: "1"},
        ) as local,
        Client(local) as client,
    ):  # fmt: skip
        yield client


def merge(scans: list[Path], out: Path, executor: Any, **options: Any) -> MergeResult:
    return batch_merge(scans, out, executor=executor, voxel_size=VOXEL, sigma_mm=SIGMA_MM, tile_cells=TILE, **options)


def assert_fits_equal(reference: CloudSnapshot, fits: dict[str, np.ndarray]) -> None:
    rows = np.argsort(reference.keys)
    np.testing.assert_array_equal(fits["keys"], reference.keys[rows])
    np.testing.assert_array_equal(fits["count"], reference.count[rows])
    np.testing.assert_allclose(fits["positions"], reference.positions[rows], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fits["fidelity"], reference.fidelity[rows], rtol=1e-12)
    np.testing.assert_allclose(fits["covariance6"], reference.covariance6[rows], rtol=1e-5, atol=1e-13)
    np.testing.assert_allclose(fits["variation"], reference.variation[rows], rtol=0, atol=1e-6)
    np.testing.assert_allclose(fits["normals"], reference.normals[rows], rtol=0, atol=1e-5)


def test_in_process_merge_and_maps_equal_one_machine(
    scans: list[Path], reference: CloudSnapshot, tmp_path: Path
) -> None:
    progress: list[tuple[str, int, int]] = []
    merged = merge(scans, tmp_path / "store", InProcess(), progress=lambda *step: progress.append(step))
    assert merged.scans == 4 and merged.cells == len(reference) and merged.tiles > 10
    assert merged.observations == int(reference.count.sum())
    assert ("scans", 4, 4) in progress and progress[-1][0] == "tiles" and progress[-1][1] == progress[-1][2]
    index = read_index(tmp_path / "store")
    assert index["cells"] == len(reference) and len(index["tiles"]) == merged.tiles
    assert max(t["cells"] for t in index["tiles"]) < len(reference) / 4  # tiles partition the cloud

    maps = batch_maps(tmp_path / "store", executor=InProcess(), stride=2)
    assert maps.cells == len(reference) and maps.tiles > merged.tiles  # plus the tiles next to occupied ones
    assert_fits_equal(reference, read_fits(tmp_path / "store"))

    volumes: Any = zarr.open_group(str(tmp_path / "store" / "maps.zarr"), mode="r")
    likelihood, confidence = volumes["likelihood"][:], volumes["confidence_map"][:]
    step, origin = volumes.attrs["step_m"], np.asarray(volumes.attrs["origin_m"])
    assert step == pytest.approx(2 * VOXEL) and likelihood.shape == confidence.shape
    rng = np.random.default_rng(7)
    near = np.argwhere(likelihood > 0)  # every sample the surface reaches, and as many far from it
    far = np.argwhere(likelihood == 0)
    picks = np.concatenate([near[rng.choice(len(near), 20000)], far[rng.choice(len(far), 20000)]])
    expected_f, expected_c = cloud_maps(reference, origin + picks * step)
    assert expected_f.max() > 0.3 and (expected_f[20000:] == 0).all()
    np.testing.assert_allclose(likelihood[tuple(picks.T)], expected_f, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(confidence[tuple(picks.T)], expected_c, rtol=1e-5, atol=1e-6)


def test_cli_on_a_local_cluster_equals_scanfuse_merge(
    scans: list[Path], reference: CloudSnapshot, tmp_path: Path
) -> None:
    script = shutil.which("scanfuse", path=os.path.dirname(sys.executable))
    assert script is not None
    common = ["--voxel", str(VOXEL), "--sigma-mm", str(SIGMA_MM)]
    run = subprocess.run(
        [script, "batch", "merge", *map(str, scans), "--out", str(tmp_path / "store"), "--tile-cells", str(TILE),
         "--scheduler", "local:2", *common],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "on Dask (local:2)" in run.stdout and "Dask dashboard at http://" in run.stdout
    assert "scans [##############################] 4/4" in run.stderr  # the progress bar reached the end
    assert f"-> {len(reference)} cells" in run.stdout
    run = subprocess.run(
        [script, "batch", "maps", str(tmp_path / "store"), "--scheduler", "local:2"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    fits = read_fits(tmp_path / "store")
    assert_fits_equal(reference, fits)

    # scanfuse merge of the same scans, read back from its PLY (float32 columns)
    assert scanfuse_main(["merge", *map(str, scans), "--out", str(tmp_path / "merge.ply"), *common]) == 0
    merged = read_cloud_ply(tmp_path / "merge.ply")
    assert len(merged) == len(fits["keys"])
    distance, order = cKDTree(fits["positions"]).query(merged.points)
    assert distance.max() < 1e-6 and len(np.unique(order)) == len(order)  # one fused point each, same place
    assert merged.normals is not None and merged.confidence is not None and merged.count is not None
    np.testing.assert_allclose(fits["normals"][order], merged.normals, atol=1e-5)
    np.testing.assert_allclose(fits["confidence"][order], merged.confidence, atol=1e-5)
    np.testing.assert_array_equal(fits["count"][order], merged.count)


def test_a_fresh_worker_compiles_the_kernels_itself_and_equals_this_process(scans: list[Path], tmp_path: Path) -> None:
    """As on a fresh install: a single-threaded worker with an empty numba cache (numba once refused to compile
    in a worker whose thread count came from NUMBA_NUM_THREADS) runs a scan task, parallel kernels included
    (a PLY scan: its scale-space fits; a recording's would compile the live path too, minutes cold)."""
    from distributed import Client, LocalCluster

    from service.batch.tasks import scan_partial

    cache = tmp_path / "numba-cache"
    options = {"voxel_size": VOXEL, "fidelity": True, "sigma_mm": SIGMA_MM, "tile_cells": TILE}
    with (
        LocalCluster(
            n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=logging.ERROR,
            env={TASK_THREADS: "1", "NUMBA_CACHE_DIR": str(cache)},
        ) as local,
        Client(local) as client,
    ):  # fmt: skip
        there = client.submit(scan_partial, str(scans[3]), 3, **options).result(timeout=300)
    assert list(cache.rglob("*.nbi")), "the worker should have compiled and cached the kernels itself"
    here = scan_partial(str(scans[3]), 3, **options)
    assert sorted(there) == sorted(here) and sum(len(table) for table in here.values()) > 20
    for tile, table in here.items():
        np.testing.assert_array_equal(there[tile].keys, table.keys)
        np.testing.assert_array_equal(there[tile].count, table.count)
        np.testing.assert_allclose(there[tile].w, table.w, rtol=1e-12)
        np.testing.assert_allclose(there[tile].s1, table.s1, rtol=1e-12)


def test_a_worker_killed_mid_job_gives_the_same_result(
    scans: list[Path], reference: CloudSnapshot, cluster: Any, tmp_path: Path
) -> None:
    job: dict[str, Any] = {}

    def run() -> None:
        try:
            job["result"] = merge(scans, tmp_path / "store", cluster)
        except BaseException as exc:  # reported by the assertion below
            job["error"] = exc

    thread = threading.Thread(target=run)
    thread.start()
    victim, deadline = None, time.monotonic() + 120
    while victim is None and time.monotonic() < deadline:
        for worker, keys in cluster.processing().items():
            if any("scan_partial" in str(key) for key in keys):
                victim = worker
        time.sleep(0.02)
    assert victim is not None, "no scan task ever ran"
    pid = cluster.run(os.getpid, workers=[victim])[victim]
    os.kill(pid, signal.SIGKILL)  # mid-scan: the scheduler must run that scan again elsewhere
    thread.join(timeout=300)
    assert not thread.is_alive() and "error" not in job, job.get("error")
    assert victim not in cluster.scheduler_info()["workers"]  # the worker was lost (its nanny started another)
    assert job["result"].cells == len(reference)
    assert_fits_equal(reference, cloud_fits(FusedCloud.from_table(read_cells(tmp_path / "store")).snapshot()))


def cloud_fits(snapshot: CloudSnapshot) -> dict[str, np.ndarray]:
    names = ("keys", "count", "positions", "fidelity", "covariance6", "variation", "normals")
    return {name: np.asarray(getattr(snapshot, name)) for name in names}


def test_bad_input_is_named_and_nothing_is_left_behind(
    scans: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(BatchError, match=r"no such scan: .*missing\.ply"):
        merge([scans[0], tmp_path / "missing.ply"], tmp_path / "out", InProcess())
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    for name in ("calibration.json", "scanfuse-recording.json", "poses.txt"):
        shutil.copy(scans[0] / name, damaged / name)
    (damaged / "depth.mcap").write_bytes((scans[0] / "depth.mcap").read_bytes()[:5000])
    with pytest.raises(BatchError, match=f"{damaged}"):
        merge([scans[3], damaged], tmp_path / "out", InProcess())
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))

    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    with pytest.raises(BatchError, match="not empty; pass --overwrite"):
        merge([scans[3]], kept, InProcess())
    assert (kept / "notes.txt").read_text() == "mine"
    with pytest.raises(BatchError, match="not a batch store"):
        batch_maps(kept, executor=InProcess())
    merge([scans[3]], tmp_path / "bunny", InProcess())
    with pytest.raises(BatchError, match="no finished maps; run scanfuse batch maps"):
        read_fits(tmp_path / "bunny")
    with pytest.raises(BatchError, match="positive divisor of the tile size"):
        batch_maps(tmp_path / "bunny", executor=InProcess(), stride=3)
    assert not (tmp_path / "bunny" / "maps.zarr").exists()
    with pytest.raises(BatchError, match="local:N needs a positive number"), open_executor("local:zero"):
        pass
    assert scanfuse_main(["batch", "maps", str(kept)]) == 1
    assert iter_sources([scans[1].parent, scans[3]]) == [scans[1], scans[2], scans[3]]  # a folder of recordings
    monkeypatch.setenv("SCANFUSE_BATCH__SCHEDULER", "local:-1")  # the setting is used when --scheduler is absent
    assert scanfuse_main(["batch", "maps", str(tmp_path / "bunny")]) == 1
    assert "local:N needs a positive number of workers, got 'local:-1'" in capsys.readouterr().err
