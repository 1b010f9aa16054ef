"""Regular sampling of the maps: axis-aligned grids in 2D/3D and plane slices through 3D clouds."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NotRequired, TypedDict, Unpack

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion._validation import as_positive_int
from fusion.local_fits import LocalFits
from fusion.maps import evaluate_maps

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class SampledMaps:
    """Both maps sampled on a regular lattice of shape S (a grid or a plane slice).

    points : (*S, d) sample positions; likelihood, confidence : (*S,) F_P and C_P there (C_P: larger means
    less confident, see :func:`fusion.confidence_map`).
    """

    points: FloatArray
    likelihood: FloatArray
    confidence: FloatArray


class PlaneSlice(TypedDict):
    """Where a plane slice lies, as keywords: those of :func:`plane_points` (``up`` may be left out)."""

    origin: ArrayLike
    normal: ArrayLike
    extent: float | tuple[float, float]
    resolution: int | tuple[int, int]
    up: NotRequired[ArrayLike | None]


def grid_points(lower: ArrayLike, upper: ArrayLike, resolution: int | Sequence[int]) -> FloatArray:
    """Cell-centred grid over the box [lower, upper]: (*resolution, d) points, first axis = first coordinate."""
    lo = np.asarray(lower, dtype=np.float64).reshape(-1)
    hi = np.asarray(upper, dtype=np.float64).reshape(-1)
    if lo.shape != hi.shape or lo.size < 2:
        raise ValueError(f"lower and upper must be points of the same dimension >= 2, got {lo.shape} and {hi.shape}")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or np.any(hi <= lo):
        raise ValueError(f"the grid box needs finite lower < upper on every axis, got {lo} and {hi}")
    res = _resolution(resolution, lo.size)
    axes = [lo[a] + (np.arange(res[a]) + 0.5) * (hi[a] - lo[a]) / res[a] for a in range(lo.size)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def plane_points(
    origin: ArrayLike,
    normal: ArrayLike,
    *,
    extent: float | tuple[float, float],
    resolution: int | tuple[int, int],
    up: ArrayLike | None = None,
) -> FloatArray:
    """Points of a square (or rectangular) slice through 3D space, as an (H, W, 3) image.

    The slice is centred on ``origin`` and orthogonal to ``normal``; ``extent`` is its side length(s)
    (width, height) and ``resolution`` its pixels (width, height). Image rows run along v, columns along
    u, where v is ``up`` projected into the plane (default: the world axis least aligned with the normal)
    and u = v x n.
    """
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    n = np.asarray(normal, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or n.shape != (3,) or not (np.isfinite(o).all() and np.isfinite(n).all()):
        raise ValueError("origin and normal must be finite 3-vectors")
    length = np.linalg.norm(n)
    if length == 0:
        raise ValueError("normal must not be the zero vector")
    n = n / length
    if up is None:
        up_vec = np.eye(3)[int(np.argmin(np.abs(n)))]
    else:
        up_vec = np.asarray(up, dtype=np.float64).reshape(-1)
    v = up_vec - np.dot(up_vec, n) * n
    if np.linalg.norm(v) < 1e-12:
        raise ValueError("up must not be parallel to the normal")
    v /= np.linalg.norm(v)
    u = np.cross(v, n)
    width, height = (float(extent), float(extent)) if isinstance(extent, (int, float)) else map(float, extent)
    if not (width > 0 and height > 0):
        raise ValueError(f"extent must be positive, got {extent!r}")
    cols, rows = _resolution(resolution, 2)
    su = (np.arange(cols) + 0.5) / cols - 0.5
    sv = 0.5 - (np.arange(rows) + 0.5) / rows  # top row = +v
    return np.asarray(o + sv[:, None, None] * height * v + su[None, :, None] * width * u)


def maps_on_grid(
    fits: LocalFits, *, lower: ArrayLike, upper: ArrayLike, resolution: int | Sequence[int]
) -> SampledMaps:
    """Both maps on the cell-centred grid of :func:`grid_points` (2D or 3D)."""
    pts = grid_points(lower, upper, resolution)
    return _sample(fits, pts)


def maps_on_plane(fits: LocalFits, **plane: Unpack[PlaneSlice]) -> SampledMaps:
    """Both maps on a plane slice through a 3D cloud (``plane``: the keywords of :func:`plane_points`); arrays
    are (H, W)."""
    if fits.dim != 3:
        raise ValueError(f"plane slices need 3D fits, these are {fits.dim}-dimensional")
    return _sample(fits, plane_points(**plane))


def _sample(fits: LocalFits, pts: FloatArray) -> SampledMaps:
    shape = pts.shape[:-1]
    f, c = evaluate_maps(fits, pts.reshape(-1, pts.shape[-1]))
    return SampledMaps(points=pts, likelihood=f.reshape(shape), confidence=c.reshape(shape))


def _resolution(resolution: int | Sequence[int], dim: int) -> list[int]:
    values = [resolution] * dim if isinstance(resolution, (int, np.integer)) else list(resolution)
    if len(values) != dim:
        raise ValueError(f"resolution needs {dim} values, got {resolution!r}")
    return [as_positive_int(r, name="resolution") for r in values]
