"""Boundary checks shared by the public functions of ``fusion`` and ``ingest``: one dtype policy, clear messages.

Every check returns the value in its checked type or raises ValueError naming the parameter. Rigid poses and
quaternions are checked in ``fusion.poses``.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# Covariances may be PSD only up to rounding: eigenvalues down to -1e-9 * (largest |eigenvalue|) pass.
_PSD_TOLERANCE = 1e-9


def as_points(points: ArrayLike, *, name: str = "points", min_count: int = 1, dim: int | None = None) -> FloatArray:
    """Return ``points`` as a C-contiguous float64 (N, d) array with d >= 2 (d = ``dim`` when given), or raise
    ValueError. With ``dim`` given, an empty 1-D array is read as no points."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric (N, {dim or 'd'}) array: {exc}") from None
    if dim is not None and arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, dim)
    if dim is not None and (arr.ndim != 2 or arr.shape[1] != dim):
        raise ValueError(f"{name} must have shape (N, {dim}), got {arr.shape}")
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (N, d), got an array of shape {arr.shape}")
    if arr.shape[1] < 2:
        raise ValueError(f"{name} must have dimension d >= 2, got shape {arr.shape}")
    if arr.shape[0] < min_count:
        raise ValueError(f"{name} needs at least {min_count} rows, got {arr.shape[0]}")
    finite = np.isfinite(arr)
    if not finite.all():  # the flat check first: the per-row one is ten times slower
        bad = ~finite.all(axis=1)
        first = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} contains NaN or inf in {int(bad.sum())} row(s), first at row {first}")
    return np.ascontiguousarray(arr)


def as_covariances(covariances: ArrayLike, *, count: int, dim: int) -> FloatArray:
    """Return per-point noise covariances as float64 (N, d, d), checked symmetric PSD, or raise."""
    try:
        arr = np.asarray(covariances, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"covariances must be a numeric (N, d, d) array: {exc}") from None
    if arr.shape != (count, dim, dim):
        raise ValueError(f"covariances must have shape ({count}, {dim}, {dim}) to match points, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("covariances contain NaN or inf")
    scale = np.abs(arr).reshape(count, -1).max(axis=1) if count else np.zeros(0)
    asym = np.abs(arr - arr.transpose(0, 2, 1)).reshape(count, -1).max(axis=1) if count else np.zeros(0)
    bad = asym > 1e-9 * np.maximum(scale, np.finfo(np.float64).tiny)
    if bad.any():
        raise ValueError(
            f"covariances must be symmetric; {int(bad.sum())} are not, first at index {int(np.flatnonzero(bad)[0])}"
        )
    if count:
        lowest = np.linalg.eigvalsh(arr)[:, 0]
        bad = lowest < -_PSD_TOLERANCE * scale
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"covariances must be positive semi-definite; {int(bad.sum())} are not, first at index {i} "
                f"(smallest eigenvalue {lowest[i]:.3g})"
            )
    return np.ascontiguousarray(0.5 * (arr + arr.transpose(0, 2, 1)))


def as_positive_float(value: object, *, name: str) -> float:
    """Return ``value`` as a finite float > 0, or raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    out = float(value)
    if not np.isfinite(out) or out <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return out


def as_non_negative_float(value: object, *, name: str) -> float:
    """Return ``value`` as a finite float >= 0, or raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (0 <= float(value) < math.inf):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def as_fraction(value: object, *, name: str, allow_zero: bool = True) -> float:
    """Return ``value`` as a float in [0, 1] (in (0, 1] unless ``allow_zero``), or raise ValueError."""
    interval = "[0, 1]" if allow_zero else "(0, 1]"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number in {interval}, got {value!r}")
    out = float(value)
    if not (0.0 <= out <= 1.0) or (out == 0.0 and not allow_zero):
        raise ValueError(f"{name} must be in {interval}, got {value!r}")
    return out


def as_positive_int(value: object, *, name: str, at_most: int | None = None) -> int:
    """Return ``value`` as an int >= 1 (and <= ``at_most`` when given), or raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if at_most is not None and int(value) > at_most:
        raise ValueError(f"{name} must be at most {at_most}, got {value!r}")
    return int(value)


def as_non_negative_int(value: object, *, name: str) -> int:
    """Return ``value`` as an int >= 0, or raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


def as_weights(weights: ArrayLike, *, count: int, name: str = "weights") -> FloatArray:
    """Return per-sample weights as a float64 (count,) array, finite and >= 0, or raise ValueError."""
    try:
        w = np.asarray(weights, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric ({count},) array: {exc}") from None
    if w.shape != (count,):
        raise ValueError(f"{name} must have shape ({count},), one per sample, got {w.shape}")
    if not np.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"{name} must be finite and >= 0")
    return w


def as_faces(faces: ArrayLike, *, vertex_count: int) -> NDArray[np.int64]:
    """Return triangle faces as an int64 (F, 3) array of indices into ``vertex_count`` vertices, F >= 1, or raise."""
    tri = np.asarray(faces)
    if tri.ndim != 2 or tri.shape[1] != 3 or not np.issubdtype(tri.dtype, np.integer):
        raise ValueError(f"faces must be an integer (F, 3) array, got {tri.dtype} of shape {tri.shape}")
    if len(tri) == 0 or tri.min() < 0 or tri.max() >= vertex_count:
        raise ValueError(f"faces must be non-empty and index the {vertex_count} vertices")
    return tri.astype(np.int64)
