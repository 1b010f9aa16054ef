"""The likelihood and uncertainty maps of a session's cloud (Eqs. 5-6; ``uncertainty`` is the paper's "confidence
map" C_P, larger = less sure, also served as ``confidence``): ``GET /sessions/{id}/maps/{kind}`` (a plane slice as
JSON, npy or PNG) and ``POST /sessions/{id}/maps/{kind}/query`` (values at given points)."""

from __future__ import annotations

import io
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response
from numpy.typing import NDArray

from fusion import cloud_maps, cloud_maps_on_plane
from service.api.deps import SessionDep
from service.api.errors import BODY_ERRORS, error_responses, with_binary_forms
from service.api.params import NONZERO_VECTOR3, VECTOR3, parse_vector, pattern_query
from service.api.schemas import MapKind, MapSlice, MapValues, QueryPoints, string_headers

SLICE_HEADERS = string_headers(
    {
        "X-Slice-U": "x,y,z: the unit axis of the columns",
        "X-Slice-V": "x,y,z: the unit axis of the rows (top row +v)",
        "X-Slice-Max": "the slice's largest value (drawn red in png)",
    }
)
AXES = {"x": [1.0, 0.0, 0.0], "y": [0.0, 1.0, 0.0], "z": [0.0, 0.0, 1.0]}

SLICE_ANSWERS = with_binary_forms(
    "json: MapSlice; npy: the (H, W) float64 array; png: jet colours",
    ("application/octet-stream", "image/png"),
    401,
    404,
    422,
    headers=SLICE_HEADERS,
)

router = APIRouter(tags=["maps"])


@router.get(
    "/sessions/{session_id}/maps/{kind}",
    response_model=MapSlice,
    responses=SLICE_ANSWERS,
)
def read_map_slice(
    session: SessionDep,
    kind: MapKind,
    response: Response,
    origin: Annotated[str, pattern_query(VECTOR3, "x,y,z of the slice centre")],
    axis: Literal["x", "y", "z"] = "z",
    normal: Annotated[str | None, pattern_query(NONZERO_VECTOR3, "x,y,z of the slice normal (instead of axis)")] = None,
    extent: Annotated[float, Query(gt=0, le=100)] = 1.0,
    resolution: Annotated[int, Query(ge=2, le=1024)] = 128,
    format: Literal["json", "npy", "png"] = "json",
) -> MapSlice | Response:
    """A plane slice of a map, normal along ``axis`` or ``normal``; ``uncertainty`` (alias ``confidence``) is the
    paper's C_P (Eq. 6): LARGER means LESS confident. png: jet colours (red high, blue low), scaled to the
    slice's maximum. Rows run along v (top row +v), columns along u (see fusion.plane_points); the headers
    ``X-Slice-U``, ``X-Slice-V`` (x,y,z) and ``X-Slice-Max`` (the value drawn red) place and scale it."""
    centre = parse_vector(origin, VECTOR3, 3, "origin")
    direction = AXES[axis]
    if normal is not None:
        direction = parse_vector(normal, VECTOR3, 3, "normal")
        if not any(direction):
            raise HTTPException(422, "normal must not be the zero vector")
    snapshot = session.snapshot()
    maps = cloud_maps_on_plane(snapshot, origin=centre, normal=direction, extent=extent, resolution=resolution)
    values = maps.likelihood if kind == "likelihood" else maps.confidence
    headers = slice_headers(maps.points, values)
    if format == "npy":
        buffer = io.BytesIO()
        np.save(buffer, values)
        return Response(buffer.getvalue(), media_type="application/octet-stream", headers=headers)
    if format == "png":
        return Response(png_of(values), media_type="image/png", headers=headers)
    response.headers.update(headers)
    return MapSlice(kind=kind, shape=(values.shape[0], values.shape[1]), values=values.tolist())


@router.post(
    "/sessions/{session_id}/maps/{kind}/query",
    response_model=MapValues,
    responses=error_responses(401, 404, *BODY_ERRORS),
)
def query_map(session: SessionDep, kind: MapKind, body: QueryPoints) -> MapValues:
    """Map values at the given points (``uncertainty``/``confidence``: C_P, larger = less sure)."""
    points = np.asarray(body.points, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(points).all():
        raise HTTPException(422, "points must be finite")
    likelihood, confidence = cloud_maps(session.snapshot(), points)
    return MapValues(kind=kind, values=(likelihood if kind == "likelihood" else confidence).tolist())


def png_of(values: NDArray[np.float64]) -> bytes:
    """(H, W) values as a jet-coloured PNG, first row at the top."""
    from matplotlib import colormaps
    from PIL import Image

    top = float(values.max())
    scaled = values / top if top > 0 else np.zeros_like(values)
    rgb = (colormaps["jet"](scaled)[..., :3] * 255).astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    return buffer.getvalue()


def slice_headers(points: NDArray[np.float64], values: NDArray[np.float64]) -> dict[str, str]:
    """X-Slice-U/V: the unit axes of an (H, W, 3) slice's columns and rows (top row +v); X-Slice-Max."""
    u = points[0, -1] - points[0, 0]
    v = points[0, 0] - points[-1, 0]
    u, v = u / (np.linalg.norm(u) or 1.0), v / (np.linalg.norm(v) or 1.0)
    return {
        "X-Slice-U": ",".join(f"{c:.6f}" for c in u),
        "X-Slice-V": ",".join(f"{c:.6f}" for c in v),
        "X-Slice-Max": f"{float(values.max()) if values.size else 0.0:.6g}",
    }
