"""``GET /sessions/{id}/cloud``: the fused cloud as JSON, a binary PLY, or the live page's float32 rows."""

from __future__ import annotations

import io
import math
from typing import Annotated, Literal

import anyio.to_thread
import numpy as np
from fastapi import APIRouter, Query, Response

from fusion import CloudSnapshot
from ingest.ply import write_snapshot_ply
from service.api.deps import SessionDep, State
from service.api.errors import with_binary_forms
from service.api.schemas import CloudJson, string_headers
from service.sessions import Session

BIN_HEADERS = string_headers({"X-Cells": "cells in the cloud", "X-Step": "every n-th was kept", "X-Voxel-Size": "m"})

CLOUD_FORMS = "json: CloudJson; ply: a binary PLY cloud; bin: float32 rows x, y, z, confidence"
CLOUD_ANSWERS = with_binary_forms(CLOUD_FORMS, ("application/octet-stream",), 401, 404, 422, headers=BIN_HEADERS)

router = APIRouter(tags=["cloud"])


@router.get("/sessions/{session_id}/cloud", response_model=CloudJson, responses=CLOUD_ANSWERS)
async def read_cloud(
    session: SessionDep,
    state: State,
    format: Literal["json", "ply", "bin"] = "json",
    max_points: Annotated[int, Query(ge=1, le=5_000_000)] = 200_000,
) -> Response:
    """The fused cloud: positions, normals, confidence, count (every n-th cell beyond max_points).

    ``format=bin`` (what the live page draws): little-endian float32 rows ``x, y, z, confidence`` (16 bytes a
    cell), with the headers ``X-Cells`` (cells in the cloud), ``X-Step`` (every n-th was kept) and
    ``X-Voxel-Size`` (metres)."""
    # at most a few at once, on threads of their own: forty large clouds rendered together starved the event
    # loop of the GIL (/health took 15 s); the others wait here, costing nothing
    return await anyio.to_thread.run_sync(lambda: cloud_answer(session, format, max_points), limiter=state.heavy_reads)


def cloud_answer(session: Session, format: str, max_points: int) -> Response:
    """The answer of :func:`read_cloud`, rendered."""
    snapshot = session.snapshot()
    step = max(1, math.ceil(len(snapshot) / max_points))
    if format == "bin":
        rows = np.empty((len(snapshot.positions[::step]), 4), dtype="<f4")
        rows[:, :3] = snapshot.positions[::step]
        rows[:, 3] = snapshot.confidence[::step]
        headers = {"X-Cells": str(len(snapshot)), "X-Step": str(step), "X-Voxel-Size": f"{snapshot.voxel_size:g}"}
        return Response(rows.tobytes(), media_type="application/octet-stream", headers=headers)
    if format == "ply":
        return Response(cloud_ply(snapshot, step=step), media_type="application/octet-stream")
    body = CloudJson(
        cells=len(snapshot),
        step=step,
        positions=np.round(snapshot.positions[::step], 5).tolist(),
        normals=np.round(snapshot.normals[::step].astype(np.float64), 4).tolist(),
        confidence=np.round(snapshot.confidence[::step].astype(np.float64), 4).tolist(),
        count=snapshot.count[::step].tolist(),
    )
    # rendered here, on this route's thread: FastAPI would render a returned model on the event loop, where a
    # large cloud's JSON holds up every other request (forty at once: /health took 15 s)
    return Response(body.model_dump_json(), media_type="application/json")


def cloud_ply(snapshot: CloudSnapshot, *, step: int) -> bytes:
    """Every ``step``-th cell of ``snapshot`` as a binary PLY cloud (``ingest.ply.write_snapshot_ply``'s layout)."""
    buffer = io.BytesIO()
    write_snapshot_ply(buffer, snapshot, step=step)
    return buffer.getvalue()
