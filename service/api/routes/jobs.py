"""Background jobs on a session's cloud: ``POST /sessions/{id}/resample``, ``/compare`` and ``/reconstruct``
(202 with the job's status), then ``GET /jobs/{id}`` (progress), ``GET /jobs/{id}/result`` and
``DELETE /jobs/{id}`` (cancel and forget). The work itself is ``service.applications``'."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, Response
from fastapi.responses import FileResponse, JSONResponse
from numpy.typing import NDArray

from service.api.deps import SessionDep, State, Station
from service.api.errors import BODY_ERRORS, error_responses
from service.api.schemas import BINARY, CompareRequest, JobStatus, ReconstructRequest, ResampleRequest
from service.applications import compare_surface, reconstruct_points, resample_snapshot
from service.jobs import Job, JobNotFound, JobResult, JobsBusy, Progress, Work
from service.sessions import Session

START_RESPONSES = error_responses(401, 404, 429, 503, *BODY_ERRORS)  # 422 also: a job's estimated cost
MAX_COORDINATE_M = 1e6  # a surface's vertices lie within this of the origin (the likelihood of farther ones overflows)
MAX_WEIGHT_M2 = 1e12  # a sample's area

router = APIRouter(tags=["jobs"])


def start_job(state: State, session: Session, kind: str, params: dict[str, Any], work: Work) -> JSONResponse:
    """Submit ``work``: 202 with the job's status and its Location; 429 when too many wait, 503 when the data
    dir cannot record it."""
    try:
        job = state.jobs.submit(station=session.station, session_id=session.id, kind=kind, params=params, work=work)
    except JobsBusy as exc:
        raise HTTPException(429, str(exc), headers={"Retry-After": "5"}) from None
    except OSError as exc:  # the data dir is full or read-only: the job could not be recorded
        raise HTTPException(503, f"cannot record the job: {exc}", headers={"Retry-After": "30"}) from None
    body = JobStatus.model_validate(job.status()).model_dump(mode="json")
    return JSONResponse(body, status_code=202, headers={"Location": f"/jobs/{job.id}"})


@router.post("/sessions/{session_id}/resample", status_code=202, response_model=JobStatus, responses=START_RESPONSES)
def resample_session(session: SessionDep, state: State, body: ResampleRequest) -> JSONResponse:
    """Start a job re-sampling the session's fused cloud (Sec. 6.1): fewer points where the confidence is
    high or more where it is low, to ``target`` points or the ``max_variation`` bound. Result: a PLY cloud."""
    snapshot = session.snapshot()  # the cloud as it is now
    server = state.settings.server
    if body.target is not None:
        largest = min(server.max_resample_points, int(server.resample_growth * len(snapshot)))
        if body.target > largest:
            raise HTTPException(
                422,
                f"target must be at most {largest} points: {server.resample_growth:g} x the cloud's {len(snapshot)} "
                f"cells (SCANFUSE_SERVER__RESAMPLE_GROWTH), at most SCANFUSE_SERVER__MAX_RESAMPLE_POINTS "
                f"({server.max_resample_points})",
            )

    def work(progress: Progress, folder: Path) -> JobResult:
        path = folder / "resampled.ply"
        summary = resample_snapshot(snapshot, path, progress=progress, **body.model_dump())
        return JobResult(summary, path, "application/octet-stream")

    return start_job(state, session, "resample", body.model_dump(), work)


@router.post("/sessions/{session_id}/compare", status_code=202, response_model=JobStatus, responses=START_RESPONSES)
def compare_session(session: SessionDep, state: State, body: CompareRequest) -> JSONResponse:
    """Start a job computing L(S) (Sec. 6) of a surface against the session's cloud: a triangle mesh
    (vertices + faces) or surface samples (vertices + weights, their areas). Result: JSON with the value."""
    vertices = np.asarray(body.vertices, dtype=np.float64)
    if not (np.abs(vertices) <= MAX_COORDINATE_M).all():  # NaN fails too
        raise HTTPException(422, f"vertices must be finite coordinates within {MAX_COORDINATE_M:g} m of the origin")
    if (body.faces is None) == (body.weights is None):
        raise HTTPException(422, "give faces (a triangle mesh) or weights (surface samples), one of them")
    faces = None if body.faces is None else np.asarray(body.faces, dtype=np.int64).reshape(-1, 3)
    if faces is not None and (faces.size == 0 or faces.min() < 0 or faces.max() >= len(vertices)):
        raise HTTPException(422, f"faces must be a non-empty list of triangles indexing the {len(vertices)} vertices")
    weights = None if body.weights is None else np.asarray(body.weights, dtype=np.float64)
    if weights is not None and (
        len(weights) != len(vertices) or not ((weights >= 0) & (weights <= MAX_WEIGHT_M2)).all()
    ):
        raise HTTPException(
            422, f"weights must be one finite, non-negative area per vertex, at most {MAX_WEIGHT_M2:g} m^2"
        )
    snapshot = session.snapshot()
    samples = compare_samples(vertices, faces, voxel_size=snapshot.voxel_size) if faces is not None else len(vertices)
    if samples > state.settings.server.max_compare_samples:
        raise HTTPException(
            422,
            f"the surface needs ~{samples} quadrature samples at this cloud's cell size, over the limit of "
            f"{state.settings.server.max_compare_samples} (SCANFUSE_SERVER__MAX_COMPARE_SAMPLES): send fewer or "
            "smaller faces",
        )

    def work(progress: Progress, folder: Path) -> JobResult:
        return JobResult(compare_surface(snapshot, vertices=vertices, faces=faces, weights=weights, progress=progress))

    params = {"vertices": len(vertices), "faces": None if faces is None else len(faces)}
    return start_job(state, session, "compare", params, work)


@router.post("/sessions/{session_id}/reconstruct", status_code=202, response_model=JobStatus, responses=START_RESPONSES)
def reconstruct_session(session: SessionDep, state: State, body: ReconstructRequest) -> JSONResponse:
    """Start a job reconstructing a watertight mesh from the session's cloud by geodesic active contours on
    its likelihood map (Sec. 6.3). Result: a binary PLY mesh."""
    largest = state.settings.server.max_reconstruct_resolution
    if body.resolution > largest:
        raise HTTPException(
            422,
            f"resolution must be at most {largest} (SCANFUSE_SERVER__MAX_RECONSTRUCT_RESOLUTION), "
            f"got {body.resolution}",
        )
    snapshot = session.snapshot()

    def work(progress: Progress, folder: Path) -> JobResult:
        path = folder / "mesh.ply"
        points = np.asarray(snapshot.positions, dtype=np.float64)
        summary = reconstruct_points(
            points, path, progress=progress, comment=f"scanfuse reconstruct of session {session.id}",
            **body.model_dump(),
        )  # fmt: skip
        return JobResult(summary, path, "application/octet-stream")

    return start_job(state, session, "reconstruct", body.model_dump(), work)


def compare_samples(vertices: NDArray[np.float64], faces: NDArray[np.int64], *, voxel_size: float) -> int:
    """An upper estimate of the quadrature samples of a mesh (V, 3), (F, 3) (``fusion.surface_quadrature``: each
    triangle split n times per side into n^2, n = its longest side / step, at most 64) with the step a quarter
    of the cell size (the kernels are at least a cell wide, so the real step is larger)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    longest = np.max([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)], 0)
    splits = np.clip(np.ceil(longest / (0.25 * voxel_size)), 1, 64)
    return int(np.sum(splits**2))


def job_of(state: State, job_id: str, who: str) -> Job:
    try:
        return state.jobs.get(job_id, station=who)
    except JobNotFound:
        raise HTTPException(404, f"no job {job_id!r}") from None


@router.get("/jobs", response_model=list[JobStatus], responses=error_responses(401))
def list_jobs(state: State, who: Station) -> list[JobStatus]:
    """The caller's jobs (queued, running, and the latest finished ones)."""
    return [JobStatus.model_validate(j.status()) for j in state.jobs.list(station=who)]


@router.get("/jobs/{job_id}", response_model=JobStatus, responses=error_responses(401, 404))
def read_job(job_id: str, state: State, who: Station) -> JobStatus:
    """A job's state (queued, running, done, failed, cancelled), progress in [0, 1], error, summary."""
    return JobStatus.model_validate(job_of(state, job_id, who).status())


@router.get(
    "/jobs/{job_id}/result",
    response_class=Response,
    responses={
        200: {
            "description": "resample, reconstruct: a binary PLY file; compare: the JSON summary",
            "content": {
                "application/json": {"schema": {"type": "object", "additionalProperties": True}},
                "application/octet-stream": BINARY,
            },
        },
        **error_responses(401, 404, 409, 410, 422, 500),
    },
)
def read_job_result(job_id: str, state: State, who: Station) -> Response:
    """A finished job's result (PLY file or JSON); 409 with Retry-After while it runs, 410 when it was
    cancelled or the server stopped before it ended (submit it again), 422 when its input could not be
    computed, 500 when it failed otherwise."""
    job = job_of(state, job_id, who)
    if job.state in ("queued", "running"):
        detail = f"job {job.id} is {job.state} ({100 * job.progress:.0f}% done)"
        raise HTTPException(409, detail, headers={"Retry-After": "1"})
    if job.state == "cancelled":
        raise HTTPException(410, f"job {job.id} was cancelled")
    if job.error_kind == "restart":
        raise HTTPException(410, f"job {job.id} failed: {job.error}")
    if job.state == "failed" or job.result is None:
        raise HTTPException(422 if job.error_kind == "input" else 500, f"job {job.id} failed: {job.error}")
    if job.result.path is None:
        return JSONResponse(job.result.summary)
    filename = f"{job.kind}-{job.id}{job.result.path.suffix}"
    return FileResponse(job.result.path, media_type=job.result.media_type, filename=filename)


@router.delete("/jobs/{job_id}", response_model=JobStatus, responses=error_responses(401, 404))
def delete_job(job_id: str, state: State, who: Station) -> JobStatus:
    """Cancel a job and forget it: from then on its routes answer 404. A queued job never runs; a running one stops
    at its next progress step. Answers the job's status as it was deleted (a queued one ``cancelled``)."""
    try:
        job = state.jobs.delete(job_id, station=who)
    except JobNotFound:
        raise HTTPException(404, f"no job {job_id!r}") from None
    return JobStatus.model_validate(job.status())
