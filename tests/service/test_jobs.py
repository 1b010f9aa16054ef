"""Background jobs over the API (re-sample, compare, reconstruct) against a real `scanfuse serve` whose session
fused a synthetic sphere (radius 0.2 m at the origin): results are checked against the known surface."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from ingest.ply import read_cloud_ply, read_ply_mesh
from tests.utils.server import ALPHA, BETA, call, running_server, server_process

pytestmark = pytest.mark.timeout(300)
RADIUS = 0.2


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    folder = tmp_path_factory.mktemp("jobs")
    env = {
        "SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}",
        "SCANFUSE_DATA_DIR": str(folder / "data"),
        "SCANFUSE_SERVER__JOBS_PENDING": "3",
    }
    with running_server(folder / "serve.log", env, "--no-default-session") as base:
        yield base


@pytest.fixture(scope="module")
def sphere(server: str) -> str:
    body = {"source": {"kind": "synthetic", "scene": "sphere", "frames": 24}}
    status, created = call("POST", f"{server}/sessions", token=ALPHA, body=body)
    assert status == 201, created
    session = str(created["id"])
    deadline = time.monotonic() + 120
    while call("GET", f"{server}/sessions/{session}", token=ALPHA)[1]["state"] != "stopped":
        assert time.monotonic() < deadline
        time.sleep(0.2)
    return session


def sphere_mesh(radius: float, count: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """A triangulated sphere at the origin: the convex hull of a Fibonacci lattice, faces facing outward."""
    i = np.arange(count) + 0.5
    polar, azimuth = np.arccos(1 - 2 * i / count), np.pi * (1 + 5**0.5) * i
    vertices = radius * np.c_[np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)]
    return vertices, ConvexHull(vertices).simplices


def finish(
    server: str, job: dict[str, Any], token: str = ALPHA, timeout_s: float = 200
) -> tuple[dict[str, Any], list[float]]:
    """Poll a job until it ends; its final status and the progress values seen."""
    seen: list[float] = []
    deadline = time.monotonic() + timeout_s
    while True:
        status, info = call("GET", f"{server}{job['status_url']}", token=token)
        assert status == 200, info
        seen.append(info["progress"])
        if info["state"] not in ("queued", "running"):
            return info, seen
        assert time.monotonic() < deadline, info
        time.sleep(0.1)


def result_file(server: str, job: dict[str, Any], path: Path) -> Path:
    status, body = call("GET", f"{server}{job['result_url']}", token=ALPHA)
    assert status == 200 and isinstance(body, bytes), body
    path.write_bytes(body)
    return path


def test_resample_halves_the_cloud_and_keeps_the_surface(server: str, sphere: str, tmp_path: Path) -> None:
    cells = call("GET", f"{server}/sessions/{sphere}", token=ALPHA)[1]["cells"]
    status, job = call("POST", f"{server}/sessions/{sphere}/resample", token=ALPHA, body={"target": cells // 2})
    assert status == 202 and job["state"] in ("queued", "running") and job["kind"] == "resample"
    info, seen = finish(server, job)
    assert info["state"] == "done" and info["progress"] == 1.0, info
    assert seen == sorted(seen)  # progress never goes back
    assert info["summary"]["input_points"] == cells and info["summary"]["points"] == cells // 2
    cloud = read_cloud_ply(result_file(server, job, tmp_path / "half.ply"))
    assert len(cloud) == cells // 2
    radii = np.linalg.norm(cloud.points, axis=1)
    assert np.median(np.abs(radii - RADIUS)) < 0.003  # a subset of cells on the sphere
    assert cloud.confidence is not None and ((cloud.confidence >= 0) & (cloud.confidence <= 1)).all()


def test_compare_scores_the_true_surface_above_offset_ones(server: str, sphere: str) -> None:
    scores = {}
    for radius in (RADIUS - 0.01, RADIUS, RADIUS + 0.01):
        vertices, faces = sphere_mesh(radius)
        body = {"vertices": vertices.tolist(), "faces": faces.tolist()}
        status, job = call("POST", f"{server}/sessions/{sphere}/compare", token=ALPHA, body=body)
        assert status == 202, job
        info, _ = finish(server, job)
        assert info["state"] == "done", info
        status, result = call("GET", f"{server}{job['result_url']}", token=ALPHA)
        assert status == 200 and result == info["summary"]
        assert result["area_m2"] == pytest.approx(4 * np.pi * radius**2, rel=0.01)
        scores[radius] = result["likelihood"]
    assert scores[RADIUS] > 2 * max(scores[RADIUS - 0.01], scores[RADIUS + 0.01]) > 0, scores


def test_reconstruct_gives_a_watertight_mesh_of_the_sphere(server: str, sphere: str, tmp_path: Path) -> None:
    body = {"resolution": 40, "iterations": 200}
    status, job = call("POST", f"{server}/sessions/{sphere}/reconstruct", token=ALPHA, body=body)
    assert status == 202, job
    info, _ = finish(server, job)
    assert info["state"] == "done", info
    vertices, faces = read_ply_mesh(result_file(server, job, tmp_path / "mesh.ply"))
    assert len(faces) == info["summary"]["triangles"] > 100
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    assert (np.unique(edges, axis=0, return_counts=True)[1] == 2).all()  # every edge in two triangles
    seen = vertices[:, 2] > 0.05  # the cameras look from above: the lower half is a guess
    assert np.median(np.abs(np.linalg.norm(vertices[seen], axis=1) - RADIUS)) < 0.01


def test_bad_requests_are_refused_at_once_and_jobs_are_private(server: str, sphere: str) -> None:
    vertices, faces = sphere_mesh(RADIUS, 100)
    cases = [
        ("resample", {}, "target"),
        ("resample", {"max_variation": 0.9}, "max_variation"),
        ("compare", {"vertices": vertices.tolist()}, "faces"),
        ("compare", {"vertices": vertices.tolist(), "faces": [[0, 1, 1000]]}, "indexing the 100 vertices"),
        ("compare", {"vertices": vertices.tolist(), "weights": [1.0]}, "one finite, non-negative area per vertex"),
        ("reconstruct", {"resolution": 4}, "resolution"),
    ]
    for kind, body, fragment in cases:
        status, answer = call("POST", f"{server}/sessions/{sphere}/{kind}", token=ALPHA, body=body)
        assert status == 422 and fragment in str(answer), (kind, body, answer)
    assert call("POST", f"{server}/sessions/{sphere}/reconstruct", token=BETA, body={})[0] == 404
    status, job = call("POST", f"{server}/sessions/{sphere}/compare", token=ALPHA, body={
        "vertices": vertices.tolist(), "faces": faces.tolist()})  # fmt: skip
    assert status == 202
    assert call("GET", f"{server}{job['status_url']}", token=BETA)[0] == 404
    assert job["id"] not in [j["id"] for j in call("GET", f"{server}/jobs", token=BETA)[1]]
    assert job["id"] in [j["id"] for j in call("GET", f"{server}/jobs", token=ALPHA)[1]]
    assert call("GET", f"{server}/jobs/no-such-job", token=ALPHA)[0] == 404
    assert finish(server, job)[0]["state"] == "done"


def test_running_jobs_can_be_deleted_and_too_many_are_refused(server: str, sphere: str) -> None:
    slow = {"resolution": 256, "iterations": 5000}
    started = []
    for _ in range(3):  # SCANFUSE_SERVER__JOBS_PENDING=3
        status, job = call("POST", f"{server}/sessions/{sphere}/reconstruct", token=ALPHA, body=slow)
        assert status == 202, job
        started.append(job)
    status, answer = call("POST", f"{server}/sessions/{sphere}/reconstruct", token=ALPHA, body=slow)
    assert status == 429 and "at most 3" in answer["detail"]
    status, answer = call("GET", f"{server}{started[0]['result_url']}", token=ALPHA)
    assert status == 409 and started[0]["id"] in answer["detail"]
    for job in started:  # DELETE cancels and forgets: the job's routes answer 404 from then on
        status, deleted = call("DELETE", f"{server}{job['status_url']}", token=ALPHA)
        assert status == 200 and deleted["id"] == job["id"] and deleted["state"] in ("running", "cancelled")
        assert call("GET", f"{server}{job['status_url']}", token=ALPHA)[0] == 404
        assert call("GET", f"{server}{job['result_url']}", token=ALPHA)[0] == 404
        assert call("DELETE", f"{server}{job['status_url']}", token=ALPHA)[0] == 404
    listed = {j["id"] for j in call("GET", f"{server}/jobs", token=ALPHA)[1]}
    assert not listed & {job["id"] for job in started}
    status, job = call("POST", f"{server}/sessions/{sphere}/resample", token=ALPHA, body={"target": 50})
    assert status == 202, (job, call("GET", f"{server}/jobs", token=ALPHA)[1])  # the queue is free again
    assert finish(server, job)[0]["state"] == "done"


def wait_stopped(server: str, session: str) -> dict[str, Any]:
    deadline = time.monotonic() + 120
    while (status := call("GET", f"{server}/sessions/{session}", token=ALPHA)[1])["state"] != "stopped":
        assert time.monotonic() < deadline, status
        time.sleep(0.2)
    return dict(status)


def wait_running(server: str, job: dict[str, Any]) -> None:
    deadline = time.monotonic() + 60
    while (info := call("GET", f"{server}{job['status_url']}", token=ALPHA)[1])["state"] != "running":
        assert info["state"] == "queued" and time.monotonic() < deadline, (info["state"], info["error"])
        time.sleep(0.1)


def test_jobs_outlive_a_restart_and_those_cut_short_say_so(tmp_path: Path) -> None:
    data = tmp_path / "data"
    env = {"SCANFUSE_TOKENS": f"alpha={ALPHA},beta={BETA}", "SCANFUSE_DATA_DIR": str(data)}
    slow = {"resolution": 256, "iterations": 5000}
    with server_process(tmp_path / "first.log", env, "--no-default-session") as (process, first):
        body = {"source": {"kind": "synthetic", "scene": "sphere", "frames": 8}}
        status, created = call("POST", f"{first}/sessions", token=ALPHA, body=body)
        assert status == 201, created
        session = created["id"]
        wait_stopped(first, session)
        status, done = call("POST", f"{first}/sessions/{session}/resample", token=ALPHA, body={"target": 100})
        assert status == 202, done
        done_info, _ = finish(first, done)
        assert done_info["state"] == "done", done_info
        result = call("GET", f"{first}{done['result_url']}", token=ALPHA)[1]
        status, killed = call("POST", f"{first}/sessions/{session}/reconstruct", token=ALPHA, body=slow)
        assert status == 202, killed
        wait_running(first, killed)
        process.kill()  # kill -9: the running job's record still says running
        process.wait(timeout=20)
    (data / "jobs" / "0123456789ab").mkdir()
    (data / "jobs" / "0123456789ab" / "job.json").write_text("{not json")
    (data / "jobs" / "README.txt").write_text("not ours")

    with running_server(tmp_path / "second.log", env, "--no-default-session") as second:
        jobs = {j["id"]: j for j in call("GET", f"{second}/jobs", token=ALPHA)[1]}
        assert set(jobs) == {done["id"], killed["id"]}
        assert jobs[done["id"]]["state"] == "done" and jobs[done["id"]]["summary"] == done_info["summary"]
        assert call("GET", f"{second}{done['result_url']}", token=ALPHA)[1] == result  # the same file, served
        assert jobs[killed["id"]]["state"] == "failed" and "server stopped" in jobs[killed["id"]]["error"]
        status, answer = call("GET", f"{second}{killed['result_url']}", token=ALPHA)
        assert status == 410 and "submit it again" in answer["detail"]
        assert call("GET", f"{second}/jobs", token=BETA)[1] == []  # still private to its station
        assert wait_stopped(second, session)["frames_integrated"] == 8  # the restored scan, fused again
        status, stopped = call("POST", f"{second}/sessions/{session}/reconstruct", token=ALPHA, body=slow)
        assert status == 202, stopped
        wait_running(second, stopped)
    assert not (data / "jobs" / "0123456789ab").exists()  # a folder without a readable record: removed
    assert (data / "jobs" / "README.txt").read_text() == "not ours"  # what is not a job folder is left alone

    with running_server(tmp_path / "third.log", env, "--no-default-session") as third:  # after a graceful stop
        info = call("GET", f"{third}{stopped['status_url']}", token=ALPHA)[1]
        assert info["state"] == "failed" and "server stopped" in info["error"], info
        assert call("GET", f"{third}{done['result_url']}", token=ALPHA)[1] == result
        assert call("DELETE", f"{third}{done['status_url']}", token=ALPHA)[0] == 200  # forgotten with its files
    assert not (data / "jobs" / done["id"]).exists()


def test_a_job_whose_result_is_not_finite_fails_as_an_input_error_and_no_nan_is_stored(tmp_path: Path) -> None:
    import json

    from service.jobs import JobManager, JobResult

    def work(progress: Any, folder: Path) -> JobResult:
        return JobResult({"likelihood": float("nan"), "area_m2": float("inf"), "cells": 3})

    manager = JobManager(folder=tmp_path)
    try:
        job = manager.submit(station="a", session_id="s", kind="compare", params={}, work=work)
        deadline = time.monotonic() + 30
        while job.state in ("queued", "running"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert job.state == "failed" and job.error_kind == "input", job.status()
        assert job.error is not None and "likelihood" in job.error and "area_m2" in job.error
        json.dumps(job.status(), allow_nan=False)  # what the API answers
        stored = (tmp_path / "jobs" / job.id / "job.json").read_text()
        json.loads(stored, parse_constant=lambda name: pytest.fail(f"job.json holds {name}"))
    finally:
        manager.close()


def test_each_station_has_its_own_job_quota_and_the_stations_take_turns(tmp_path: Path) -> None:
    import threading

    from service.jobs import JobManager, JobResult, JobsBusy

    release, ran = threading.Event(), []

    def work_of(name: str) -> Any:
        def work(progress: Any, folder: Path) -> JobResult:
            release.wait(30)
            ran.append(name)
            return JobResult({"name": name})

        return work

    manager = JobManager(folder=tmp_path, workers=1, max_pending=4)
    try:
        for i in range(4):
            manager.submit(station="a", session_id="s", kind="compare", params={}, work=work_of(f"a{i}"))
        with pytest.raises(JobsBusy) as busy:
            manager.submit(station="a", session_id="s", kind="compare", params={}, work=work_of("a4"))
        assert "this station has 4" in str(busy.value) and "SCANFUSE_SERVER__JOBS_PENDING" in str(busy.value)
        for i in range(2):  # another station is not refused, and is not told how many jobs a has
            manager.submit(station="b", session_id="t", kind="compare", params={}, work=work_of(f"b{i}"))
        release.set()
        deadline = time.monotonic() + 30
        while len(ran) < 6:
            assert time.monotonic() < deadline, ran
            time.sleep(0.05)
        assert ran == ["a0", "a1", "b0", "a2", "b1", "a3"], ran  # a0 was running; then turn by turn
    finally:
        release.set()
        manager.close()
