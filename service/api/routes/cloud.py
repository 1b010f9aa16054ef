"""``GET /sessions/{id}/cloud``: the fused cloud as JSON, a binary PLY, or the live page's float32 rows."""

from __future__ import annotations

import io
import math
import threading
import weakref
from collections import OrderedDict
from collections.abc import Callable
from typing import Annotated, Any, Literal

import anyio.to_thread
import numpy as np
import pydantic_core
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
    """The answer of :func:`read_cloud`, rendered once per state of the cloud (see :class:`RenderedClouds`)."""
    snapshot = session.snapshot()
    step = max(1, math.ceil(len(snapshot) / max_points))
    version = (snapshot.frames, snapshot.stale_frames, len(snapshot))
    rendered = RENDERED.get(session, (format, step), version, lambda: render_cloud(snapshot, format, step))
    body, media_type, headers = rendered
    return Response(body, media_type=media_type, headers=headers)


Rendered = tuple[bytes, str, dict[str, str]]


def render_cloud(snapshot: CloudSnapshot, format: str, step: int) -> Rendered:
    """Every ``step``-th cell of ``snapshot`` in ``format``: (body, media type, headers)."""
    if format == "bin":
        rows = np.empty((len(snapshot.positions[::step]), 4), dtype="<f4")
        rows[:, :3] = snapshot.positions[::step]
        rows[:, 3] = snapshot.confidence[::step]
        headers = {"X-Cells": str(len(snapshot)), "X-Step": str(step), "X-Voxel-Size": f"{snapshot.voxel_size:g}"}
        return rows.tobytes(), "application/octet-stream", headers
    if format == "ply":
        return cloud_ply(snapshot, step=step), "application/octet-stream", {}
    # CloudJson's fields, from plain lists: validating a model of 10^5 vectors cost half of the rendering
    body = {
        "cells": len(snapshot),
        "step": step,
        "positions": np.round(snapshot.positions[::step], 5).tolist(),
        "normals": np.round(snapshot.normals[::step].astype(np.float64), 4).tolist(),
        "confidence": np.round(snapshot.confidence[::step].astype(np.float64), 4).tolist(),
        "count": snapshot.count[::step].tolist(),
    }
    # rendered here, on this route's thread: FastAPI would render a returned model on the event loop, where a
    # large cloud's JSON holds up every other request (forty at once: /health took 15 s)
    return pydantic_core.to_json(body), "application/json", {}


class RenderedClouds:
    """Renderings of sessions' clouds per (format, step), kept while the cloud is unchanged, least recently used
    dropped beyond ``kept_bytes`` in all.

    A cloud changes only by fusing a frame or refreshing its statistics, so its (frames, stale frames, cells)
    names what a snapshot holds. Viewers reading an unchanged cloud share one rendering (a large cloud's JSON is
    ~0.4 s of CPU: forty viewers at once timed out); requests for the same rendering wait for the one under way
    instead of rendering it again. A session's renderings are dropped with it."""

    def __init__(self, kept_bytes: int = 256 << 20) -> None:
        self.kept_bytes = kept_bytes
        self._lock = threading.Lock()
        self._slots: OrderedDict[tuple[int, Any], _Slot] = OrderedDict()  # by (id(session), kind), oldest first
        self._sessions: set[int] = set()

    def get(self, session: object, kind: Any, version: Any, render: Callable[[], Rendered]) -> Rendered:
        """The rendering of ``kind`` at ``version``: the kept one, or ``render()`` (kept in its place)."""
        key = (id(session), kind)
        with self._lock:
            if id(session) not in self._sessions:
                self._sessions.add(id(session))
                weakref.finalize(session, self._forget, id(session))
            slot = self._slots.setdefault(key, _Slot())
            self._slots.move_to_end(key)
        with slot.lock:
            if slot.rendered is None or slot.version != version:
                slot.rendered, slot.version = render(), version
                self._trim(keep=key)
            return slot.rendered

    def _trim(self, *, keep: tuple[int, Any]) -> None:
        with self._lock:
            total = self._bytes_locked()
            for key in list(self._slots):
                if total <= self.kept_bytes:
                    break
                rendered = self._slots[key].rendered
                if key != keep and rendered is not None:
                    del self._slots[key]  # a reader holding it still answers with it
                    total -= len(rendered[0])

    def _forget(self, session_id: int) -> None:
        with self._lock:
            self._sessions.discard(session_id)
            for key in [key for key in self._slots if key[0] == session_id]:
                del self._slots[key]

    @property
    def bytes_kept(self) -> int:
        with self._lock:
            return self._bytes_locked()

    def _bytes_locked(self) -> int:
        return sum(len(slot.rendered[0]) for slot in self._slots.values() if slot.rendered is not None)

    def __len__(self) -> int:
        """Sessions with a rendering kept."""
        with self._lock:
            return len({key[0] for key in self._slots})


class _Slot:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.version: Any = None
        self.rendered: Rendered | None = None


RENDERED = RenderedClouds()


def cloud_ply(snapshot: CloudSnapshot, *, step: int) -> bytes:
    """Every ``step``-th cell of ``snapshot`` as a binary PLY cloud (``ingest.ply.write_snapshot_ply``'s layout)."""
    buffer = io.BytesIO()
    write_snapshot_ply(buffer, snapshot, step=step)
    return buffer.getvalue()
