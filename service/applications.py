"""The paper's Section 6 applications on a fused cloud: what the CLI commands and the API's jobs run.

Each takes plain arrays (a snapshot's or a PLY file's), reports progress in [0, 1] and writes its result file.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

import fusion
from fusion import CloudSnapshot, snapshot_fits
from fusion.local_fits import DEFAULT_CUTOFF
from ingest.ply import write_cloud_ply, write_ply_mesh

Progress = Callable[[float], None]


def resample_points(
    points: NDArray[np.float64],
    *,
    target: int | None,
    max_variation: float | None,
    up: bool,
    scale: float,
    k: int = 8,
    cutoff: float = DEFAULT_CUTOFF,
    progress: Progress | None = None,
) -> tuple[NDArray[np.float64], fusion.LocalFits]:
    """Down- or up-sample (N, 3) points (Sec. 6.1): towards ``target`` (up when it exceeds N) or the error bound
    ``max_variation`` (``up`` chooses). Returns the (M, 3) points and their fits (Eq. 11's ``scale``, ``k``
    neighbours, kernels cut at ``cutoff`` sigma); a ``target`` of N keeps the points as they are."""
    if target is None and max_variation is None:
        raise ValueError("give a target number of points or a max_variation bound")
    if target == len(points):
        return points, fusion.analyze(points, scale=scale, k=k, cutoff=cutoff)
    direction_up = up if target is None else target > len(points)
    run = fusion.upsample if direction_up else fusion.downsample
    result = run(points, target=target, max_variation=max_variation, scale=scale, k=k, cutoff=cutoff, progress=progress)
    return result.points, result.fits


def write_resampled_cloud(
    path: Path,
    *,
    source_points: NDArray[np.float64],
    covariances: NDArray[np.float64] | None,
    fidelity: NDArray[Any] | None,
    count: NDArray[Any] | None,
    points: NDArray[np.float64],
    fits: fusion.LocalFits,
    comment: str,
) -> None:
    """Write re-sampled ``points`` in scanfuse's cloud layout: kept points keep their properties, inserted ones
    take those of their nearest source point; normals and confidence (1 - 3 lambda_i) are the new fits'."""
    n = len(source_points)
    _, source = cKDTree(source_points).query(points)
    write_cloud_ply(
        path,
        points,
        normals=fits.normals,
        confidence=fits.confidence,
        fidelity=(np.ones(n) if fidelity is None else fidelity)[source],
        count=(np.ones(n) if count is None else count)[source],
        covariances=(np.zeros((n, 3, 3)) if covariances is None else covariances)[source],
        comment=comment,
    )


def resample_snapshot(
    snapshot: CloudSnapshot,
    path: Path,
    *,
    target: int | None,
    max_variation: float | None,
    up: bool,
    scale: float,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Re-sample a fused cloud's cells into the PLY ``path``; returns the counts and the largest lambda."""
    points = np.asarray(snapshot.positions, dtype=np.float64)
    if len(points) < 10:
        raise ValueError(f"the cloud has {len(points)} cells: too few to re-sample (fuse some frames first)")
    kept, fits = resample_points(
        points, target=target, max_variation=max_variation, up=up, scale=scale, progress=progress
    )
    write_resampled_cloud(
        path,
        source_points=points,
        covariances=snapshot.covariances,
        fidelity=snapshot.fidelity,
        count=snapshot.count,
        points=kept,
        fits=fits,
        comment="scanfuse resample of a session's fused cloud: confidence = 1 - 3 lambda_i of the re-sampled cloud",
    )
    return {"input_points": len(points), "points": len(kept), "max_variation": float(fits.variation.max())}


def compare_surface(
    snapshot: CloudSnapshot,
    *,
    vertices: NDArray[np.float64],
    faces: NDArray[np.int64] | None,
    weights: NDArray[np.float64] | None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """L(S) of a mesh (vertices, faces) or of weighted samples against the fused cloud's fits (Sec. 6)."""
    if len(snapshot) == 0:
        raise ValueError("the session's cloud is empty: nothing to compare against")
    if (faces is None) == (weights is None):
        raise ValueError("give faces (a triangle mesh) or weights (surface samples), one of them")
    if progress is not None:
        progress(0.05)
    fits = snapshot_fits(snapshot)
    if progress is not None:
        progress(0.3)
    report = None if progress is None else (lambda f: progress(0.3 + 0.7 * f))
    value = fusion.surface_likelihood(fits, vertices, faces=faces, weights=weights, progress=report)
    if faces is not None:
        a, b, c = (vertices[faces[:, i]] for i in range(3))
        size = float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())
    elif weights is not None:
        size = float(np.sum(weights))
    return {
        "likelihood": value,
        "area_m2": size,
        "cells": len(snapshot),
        "note": "L(S) = (1/|S|) integral of F_P over S; higher: S explains the points better",
    }


def reconstruct_points(
    points: NDArray[np.float64],
    path: Path,
    *,
    resolution: int,
    scale: float,
    iterations: int,
    k: int = 8,
    cutoff: float = DEFAULT_CUTOFF,
    progress: Progress | None = None,
    comment: str = "",
) -> dict[str, Any]:
    """A watertight mesh by geodesic active contours (Sec. 6.3) written as PLY ``path``; returns its size."""
    vertices, faces = fusion.reconstruct_mesh(
        points, resolution=resolution, scale=scale, k=k, cutoff=cutoff, iterations=iterations, progress=progress
    )
    write_ply_mesh(path, vertices, faces, comment=comment)
    return {"vertices": len(vertices), "triangles": len(faces), "resolution": resolution}


def load_scan(path: Path, *, voxel: float, sigma_mm: float | None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(points (N, 3), covariances (N, 3, 3)) of one scan for merging (Sec. 6.2): a PLY file, or a recording or
    dataset folder fused on its own at ``voxel`` metres. ``sigma_mm`` states the noise of PLY files that carry
    no covariances (isotropic)."""
    from ingest import open_source
    from ingest.ply import read_cloud_ply
    from service.pipeline import ScanSession, replay

    if path.suffix.lower() == ".ply":
        cloud = read_cloud_ply(path)
        if cloud.covariances is not None:
            return cloud.points, cloud.covariances
        if sigma_mm is None:
            raise ValueError(f"{path}: the PLY has no covariances; state its noise with --sigma-mm")
        return cloud.points, np.tile(np.eye(3) * (sigma_mm * 1e-3) ** 2, (len(cloud.points), 1, 1))
    session = ScanSession(voxel_size=voxel)
    replay(open_source(frame_source_kind(path), path=path), session)
    snapshot = session.snapshot()
    return np.asarray(snapshot.positions), snapshot.covariances


def frame_source_kind(path: Path) -> Literal["recording", "dataset"]:
    """The ingest source that reads ``path``: a file (a packed .tar) or a folder holding a recording is a
    "recording"; any other folder is a "dataset" (ingest then detects its layout)."""
    from ingest.recording import is_recording

    return "recording" if (path.is_file() or is_recording(path)) else "dataset"
