"""Boundary checks shared by the public functions of ``fusion``: one dtype policy, clear messages."""

from __future__ import annotations

import numbers

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# Covariances may be PSD only up to rounding: eigenvalues down to -1e-9 * (largest |eigenvalue|) pass.
_PSD_TOLERANCE = 1e-9


def as_points(points: ArrayLike, *, name: str = "points", min_count: int = 1) -> FloatArray:
    """Return ``points`` as a C-contiguous float64 (N, d) array with d >= 2, or raise ValueError."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric (N, d) array: {exc}") from None
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (N, d), got an array of shape {arr.shape}")
    if arr.shape[1] < 2:
        raise ValueError(f"{name} must have dimension d >= 2, got shape {arr.shape}")
    if arr.shape[0] < min_count:
        raise ValueError(f"{name} needs at least {min_count} rows, got {arr.shape[0]}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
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


def as_positive_int(value: object, *, name: str) -> int:
    """Return ``value`` as an int >= 1, or raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if int(value) < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)
