"""Sec. 6.3 / Fig. 10: geodesic active contours on the likelihood map ([CKS97]), in 2D and 3D."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from scipy.spatial import cKDTree

import fusion
from fusion import geodesic_flow, reconstruct_curve, reconstruct_mesh, stopping_function
from fusion.reconstruction import distance_to_mesh
from service.cli.paper_figures import active_contour_reconstruction, curve_point, noisy_curve


def _disc(size: int, radius: float) -> np.ndarray:
    y, x = np.mgrid[0:size, 0:size]
    return np.asarray((x - size / 2) ** 2 + (y - size / 2) ** 2 < radius**2)


def _area_radius(phi: np.ndarray) -> float:
    return float(np.sqrt((phi < 0).sum() / np.pi))


def test_without_data_the_flow_is_curvature_motion() -> None:
    # g = 1: phi_t = kappa |grad phi|, a circle shrinks as r^2 = r0^2 - 2 t (time in voxels^2).
    result = geodesic_flow(np.ones((120, 120)), _disc(120, 40.0), iterations=400)
    time = 400 * 0.8 / 4  # the step at the CFL limit in 2D
    assert _area_radius(result.phi) == pytest.approx(np.sqrt(40.0**2 - 2 * time), abs=0.5)


def test_balloon_inflates_a_circle_evenly() -> None:
    # c = -1: the front moves out at unit speed less the curvature, dr/dt = 1 - 1/r.
    result = geodesic_flow(np.ones((120, 120)), _disc(120, 10.0), balloon=-1.0, iterations=150)
    y, x = np.mgrid[0:120, 0:120]
    front = np.abs(result.phi) <= 0.5
    radius = np.hypot(x[front] - 60, y[front] - 60)
    assert _area_radius(result.phi) == pytest.approx(38.6, abs=1.0)
    assert radius.max() - radius.min() < 2.5  # round, not a diamond


def test_stopping_function_is_one_off_the_data_and_small_on_it() -> None:
    g = stopping_function(np.array([0.0, 1.0, 4.0]), reference=1.0)
    np.testing.assert_allclose(g, [1.0, 0.5, 1.0 / 17.0])
    with pytest.raises(ValueError, match="reference must be a positive"):
        stopping_function(np.ones(3), reference=0.0)
    with pytest.raises(ValueError, match=">= 0"):
        stopping_function(-np.ones(3), reference=1.0)


def _truth() -> np.ndarray:
    return curve_point(np.linspace(0, 2 * np.pi, 20000, endpoint=False))


def _distances(line: np.ndarray) -> tuple[float, float]:
    truth = _truth()
    return float(cKDTree(truth).query(line)[0].mean()), float(cKDTree(line).query(truth)[0].mean())


def test_fig10_contour_from_a_circle_finds_the_curve_through_the_noise() -> None:
    result = active_contour_reconstruction()
    assert result.level_set.converged
    assert len(result.polylines) == 1
    line = result.polylines[0]
    assert np.allclose(line[0], line[-1])  # closed
    there, back = _distances(line)
    noise = 0.03
    assert there < 0.8 * noise and back < 0.8 * noise
    # The noisy samples themselves are farther from the curve than the reconstruction is.
    assert cKDTree(_truth()).query(noisy_curve())[0].mean() > there
    # It started as the circle in the middle and grew.
    first = fusion.contour_polylines(result.level_set.history[0], result.grid)[0]
    assert np.abs(np.linalg.norm(first, axis=1) - 0.15).max() < 0.03


def test_automatic_initial_contour_in_2d() -> None:
    result = reconstruct_curve(noisy_curve())
    assert result.level_set.converged and len(result.polylines) == 1
    there, back = _distances(result.polylines[0])
    assert there < 0.025 and back < 0.025


def test_initial_contour_encloses_the_samples() -> None:
    pts = noisy_curve()
    grid = fusion.grid_points([-2.0, -1.0], [2.0, 1.0], (160, 80))
    mask = fusion.initial_contour(pts, grid, voxel=0.025)
    inside = mask[tuple(np.clip(np.round((pts - grid[0, 0]) / 0.025).astype(int), 0, [159, 79]).T)]
    assert inside.mean() > 0.99
    assert mask[80, 40]  # the middle of the curve is inside: the shell was filled
    assert not mask[0].any() and not mask[:, 0].any()


def _edges_shared_twice(faces: np.ndarray) -> bool:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def test_noisy_sphere_gives_a_watertight_sphere(rng: np.random.Generator) -> None:
    d = rng.normal(size=(4000, 3))
    samples = d / np.linalg.norm(d, axis=1)[:, None] + rng.normal(scale=0.01, size=(4000, 3))
    seen: list[float] = []
    vertices, faces = reconstruct_mesh(samples, resolution=40, progress=seen.append)
    assert _edges_shared_twice(faces)
    assert np.abs(np.linalg.norm(vertices, axis=1) - 1.0).max() < 0.04  # voxel: 0.055
    volume = np.einsum("ij,ij->i", vertices[faces[:, 0]], np.cross(vertices[faces[:, 1]], vertices[faces[:, 2]])).sum()
    assert volume / 6 == pytest.approx(4 * np.pi / 3, rel=0.05)  # outward-facing triangles
    assert seen[-1] == 1.0 and np.all(np.diff(seen) >= 0) and len(seen) > 3


def test_progress_comes_after_each_flow_step_and_each_chunk_of_the_grid(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A job is cancelled (and a server stops) at a progress report: the flow reports after every step, and the
    likelihood on the grid after every ``QUERY_CHUNK`` cells (before: once per convergence check, 10 voxels of
    front travel, and not at all while a 256^3 grid's likelihood took 44 s)."""
    seen: list[float] = []
    result = geodesic_flow(np.ones((60, 60)), _disc(60, 20.0), iterations=40, progress=seen.append)
    assert result.iterations == 40
    assert seen == [(k + 1) / 40 for k in range(40)] + [1.0]

    import fusion.maps

    monkeypatch.setattr(fusion.maps, "QUERY_CHUNK", 1000)
    d = rng.normal(size=(2000, 3))
    samples = d / np.linalg.norm(d, axis=1)[:, None]
    seen.clear()
    reconstruct_mesh(samples, resolution=32, iterations=5, progress=seen.append)
    likelihood_phase = [f for f in seen if 0.1 < f < 0.3]
    assert len(likelihood_phase) >= 5 and likelihood_phase == sorted(likelihood_phase)
    assert seen[-1] == 1.0 and np.all(np.diff(seen) >= 0)


def test_open_data_still_gives_a_closed_mesh(rng: np.random.Generator) -> None:
    d = rng.normal(size=(3000, 3))
    sphere = d / np.linalg.norm(d, axis=1)[:, None]
    dome = sphere[sphere[:, 2] > 0]  # a hemisphere: the flow spans its rim
    vertices, faces = reconstruct_mesh(dome, resolution=40)
    assert _edges_shared_twice(faces)
    on_dome = vertices[:, 2] > 0.2
    assert np.abs(np.linalg.norm(vertices[on_dome], axis=1) - 1.0).max() < 0.06


def test_real_bunny_scan_sample() -> None:
    from ingest.ply import read_ply_points
    from ingest.sample_data import sample_path

    scan = read_ply_points(sample_path("bunny/bun000-every20th.ply"))
    vertices, faces = reconstruct_mesh(scan, resolution=48)
    assert _edges_shared_twice(faces)
    voxel = 1.1 * float((scan.max(axis=0) - scan.min(axis=0)).max()) / 48
    assert np.median(distance_to_mesh(scan, vertices, faces)) < 0.5 * voxel


InsideFunction = Callable[[np.ndarray], np.ndarray]


@pytest.mark.parametrize(
    ("g", "initial", "kwargs", "message"),
    [
        (np.ones((8, 8)), np.ones((8, 8), bool), {}, "initial contour is empty"),
        (np.ones((8, 8)), np.zeros((8, 7), bool), {}, "bool array of shape"),
        (np.zeros((8, 8)), _disc(8, 2), {}, r"in \(0, 1\]"),
        (np.ones(8), np.ones(8, bool), {}, "2D or 3D grid"),
        (np.ones((8, 8)), _disc(8, 2), {"band": 1.0}, "at least 2 voxels"),
        (np.ones((8, 8)), _disc(8, 2), {"iterations": 0}, "iterations must be a positive"),
    ],
)
def test_geodesic_flow_names_bad_input(
    g: np.ndarray, initial: np.ndarray, kwargs: dict[str, float], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        geodesic_flow(g, initial, **kwargs)  # type: ignore[arg-type]


def test_reconstructions_name_bad_input(rng: np.random.Generator) -> None:
    with pytest.raises(ValueError, match=r"3D points \(N, 3\)"):
        reconstruct_mesh(rng.normal(size=(50, 2)))
    with pytest.raises(ValueError, match=r"2D points \(N, 2\)"):
        reconstruct_curve(rng.normal(size=(50, 3)))
    with pytest.raises(ValueError, match="bool mask of shape"):
        reconstruct_curve(noisy_curve(), initial=lambda x: x[..., 0])
    with pytest.raises(ValueError, match="all coincide"):
        reconstruct_mesh(np.zeros((20, 3)))


def test_projecting_the_vertices_onto_the_data_brings_the_mesh_to_it(rng: np.random.Generator) -> None:
    from ingest.ply import read_ply_points
    from ingest.sample_data import sample_path

    d = rng.normal(size=(4000, 3))
    sphere = d / np.linalg.norm(d, axis=1)[:, None] + rng.normal(scale=0.01, size=(4000, 3))
    on_grid, grid_faces = reconstruct_mesh(sphere, resolution=40, project=False)
    projected, faces = reconstruct_mesh(sphere, resolution=40)
    np.testing.assert_array_equal(faces, grid_faces)  # the same connectivity: still watertight
    error = {
        name: np.median(np.abs(np.linalg.norm(v, axis=1) - 1.0)) for name, v in (("grid", on_grid), ("p", projected))
    }
    assert error["p"] < 0.8 * error["grid"], error  # the samples' own noise (0.01) bounds it here

    scan = read_ply_points(sample_path("bunny/bun000-every20th.ply"))
    on_grid, grid_faces = reconstruct_mesh(scan, resolution=48, project=False)
    projected, faces = reconstruct_mesh(scan, resolution=48)
    before = np.median(distance_to_mesh(scan, on_grid, grid_faces))
    after = np.median(distance_to_mesh(scan, projected, faces))
    assert after < 0.5 * before, (after, before)
