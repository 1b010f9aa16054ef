"""Sec. 6: L(S) = (1/|S|) int_S F_P scores the surface a point cloud was sampled from above its distortions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import fusion
from fusion import surface_likelihood, surface_quadrature
from service.cli.paper_figures import curve_point, noisy_curve


def _closed_curve(count: int = 2000) -> np.ndarray:
    return curve_point(np.linspace(0, 2 * np.pi, count, endpoint=False))


def _curve_normals(line: np.ndarray) -> np.ndarray:
    tangent = np.roll(line, -1, axis=0) - np.roll(line, 1, axis=0)
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    return normal / np.linalg.norm(normal, axis=1)[:, None]


def _smooth_polyline(line: np.ndarray, rounds: int) -> np.ndarray:
    out = line.copy()
    for _ in range(rounds):
        out = 0.5 * out + 0.25 * (np.roll(out, 1, axis=0) + np.roll(out, -1, axis=0))
    return out


def test_true_curve_scores_above_offset_smoothed_and_perturbed_ones(rng: np.random.Generator) -> None:
    fits = fusion.analyze(noisy_curve(), scale=1.5)
    true = _closed_curve()
    score = surface_likelihood(fits, true, closed=True)
    normals = _curve_normals(true)
    rivals = {
        "offset out": true + 0.05 * normals,
        "offset in": true - 0.05 * normals,
        "smoothed": _smooth_polyline(true, 20000),  # loses the waist and the lobes' ends
        "perturbed": true + rng.normal(scale=0.03, size=true.shape),
    }
    for name, rival in rivals.items():
        assert surface_likelihood(fits, rival, closed=True) < 0.9 * score, name
    # A larger offset scores lower still: L(S) falls off with the distance from the data.
    far = surface_likelihood(fits, true + 0.1 * normals, closed=True)
    assert far < surface_likelihood(fits, rivals["offset out"], closed=True)


def test_score_does_not_depend_on_how_finely_the_curve_is_given() -> None:
    fits = fusion.analyze(noisy_curve(), scale=1.5)
    coarse = surface_likelihood(fits, _closed_curve(600), closed=True)
    fine = surface_likelihood(fits, _closed_curve(6000), closed=True)
    assert fine == pytest.approx(coarse, rel=0.01)
    # Open polylines: the same curve cut in two scores as the length-weighted mean of its halves.
    line = _closed_curve(2000)
    first, second = np.concatenate([line[:1000], line[1000:1001]]), np.concatenate([line[1000:], line[:1]])
    _, w1 = surface_quadrature(first, step=0.01)
    _, w2 = surface_quadrature(second, step=0.01)
    halves = (w1.sum() * surface_likelihood(fits, first) + w2.sum() * surface_likelihood(fits, second)) / (
        w1.sum() + w2.sum()
    )
    assert halves == pytest.approx(surface_likelihood(fits, line, closed=True), rel=0.01)
    # Samples with area weights give the same number as the polyline they came from.
    points, weights = surface_quadrature(line, closed=True, step=0.01)
    assert surface_likelihood(fits, points, weights=weights) == pytest.approx(
        surface_likelihood(fits, line, closed=True, step=0.01), rel=1e-12
    )


def _sphere_mesh(radius: float = 1.0, cells: int = 40) -> tuple[np.ndarray, np.ndarray]:
    from skimage.measure import marching_cubes

    axis = np.linspace(-1.3, 1.3, cells)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1)
    vertices, faces, _, _ = marching_cubes(
        np.linalg.norm(grid, axis=-1) - radius, 0.0, spacing=(axis[1] - axis[0],) * 3
    )
    return vertices + axis[0], faces.astype(np.int64)


def test_quadrature_measures_length_and_area() -> None:
    _, weights = surface_quadrature(_closed_curve(4000), closed=True, step=0.01)
    dense = _closed_curve(200000)
    exact = np.linalg.norm(np.roll(dense, -1, axis=0) - dense, axis=1).sum()
    assert weights.sum() == pytest.approx(exact, rel=1e-5)
    vertices, faces = _sphere_mesh()
    points, area = surface_quadrature(vertices, faces=faces, step=0.02)
    assert area.sum() == pytest.approx(4 * np.pi, rel=0.01)
    assert np.abs(np.linalg.norm(points, axis=1) - 1).max() < 0.01


def test_true_sphere_scores_above_offset_and_perturbed_meshes(rng: np.random.Generator) -> None:
    d = rng.normal(size=(1500, 3))
    samples = d / np.linalg.norm(d, axis=1)[:, None] + rng.normal(scale=0.01, size=(1500, 3))
    fits = fusion.analyze(samples, scale=1.5)
    vertices, faces = _sphere_mesh(cells=30)
    step = float(np.median(fits.sigma))
    score = surface_likelihood(fits, vertices, faces=faces, step=step)
    normals = vertices / np.linalg.norm(vertices, axis=1)[:, None]
    for name, moved in {
        "offset out": vertices * 1.05,
        "offset in": vertices * 0.95,
        "perturbed": vertices + rng.normal(scale=0.06, size=vertices.shape),
        "squashed": vertices * np.array([1.0, 1.0, 0.9]),
    }.items():
        assert surface_likelihood(fits, moved, faces=faces, step=step) < 0.9 * score, name
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)


def test_a_large_quadrature_reports_progress_per_chunk_and_scores_the_same(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """F_P over the quadrature points is taken a chunk at a time with a progress report after each (a compare
    job is cancelled at a report; 2 M points, the default quota, were one uninterruptible call): the score is
    that of the sphere's samples weighted by their areas, chunked or not."""
    import fusion.maps

    d = rng.normal(size=(1500, 3))
    fits = fusion.analyze(d / np.linalg.norm(d, axis=1)[:, None], scale=1.5)
    vertices, faces = _sphere_mesh(cells=30)
    points, weights = surface_quadrature(vertices, faces=faces, step=0.02)
    whole = float(np.dot(weights, fusion.likelihood_map(fits, points)) / weights.sum())
    monkeypatch.setattr(fusion.maps, "QUERY_CHUNK", 1000)
    seen: list[float] = []
    score = surface_likelihood(fits, vertices, faces=faces, step=0.02, progress=seen.append)
    assert score == pytest.approx(whole, rel=1e-12)
    assert len(seen) == -(-len(points) // 1000) >= 5
    assert seen == sorted(seen) and seen[-1] == 1.0


def _mesh_part(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.unique(faces[keep])
    index = np.full(len(vertices), -1)
    index[used] = np.arange(len(used))
    return vertices[used], index[faces[keep]]


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    face_normals = np.cross(
        vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
    )
    out = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(out, faces[:, corner], face_normals)
    return out / np.linalg.norm(out, axis=1)[:, None]


def _laplacian(vertices: np.ndarray, faces: np.ndarray, rounds: int) -> np.ndarray:
    out = vertices.copy()
    for _ in range(rounds):
        total, count = np.zeros_like(out), np.zeros(len(out))
        for a, b in ((0, 1), (1, 2), (2, 0)):
            for i, j in ((a, b), (b, a)):
                np.add.at(total, faces[:, i], out[faces[:, j]])
                np.add.at(count, faces[:, i], 1.0)
        out = 0.5 * out + 0.5 * total / count[:, None]
    return out


@pytest.mark.shared_data
def test_bun_zipper_scores_above_its_distortions_on_the_real_scan(shared_data: Path, rng: np.random.Generator) -> None:
    from ingest.ply import read_ply_mesh, read_ply_points

    folder = shared_data / "stanford-bunny-scans"
    scan = read_ply_points(folder / "data" / "bun000.ply")  # bun000's pose is the identity: zipper's frame
    sample = scan[rng.choice(len(scan), 8000, replace=False)]
    fits = fusion.analyze(sample, scale=1.5)
    vertices, faces = read_ply_mesh(folder / "reconstruction" / "bun_zipper.ply")
    seen = cKDTree(sample).query(vertices[faces].mean(axis=1))[0] < 0.001  # the part of the mesh the scan saw
    part, tri = _mesh_part(vertices, faces, seen)
    step = float(np.median(fits.sigma))  # one quadrature point per zipper triangle: fast, and enough here
    score = surface_likelihood(fits, part, faces=tri, step=step)
    normals = _vertex_normals(part, tri)
    rivals = {
        "offset out 1 mm": part + 0.001 * normals,
        "offset in 1 mm": part - 0.001 * normals,
        "smoothed": _laplacian(part, tri, 20),
        "perturbed 0.5 mm": part + rng.normal(scale=0.0005, size=part.shape),
    }
    scores = {name: surface_likelihood(fits, rival, faces=tri, step=step) for name, rival in rivals.items()}
    assert all(value < score for value in scores.values()), (score, scores)
    assert scores["offset out 1 mm"] < 0.8 * score and scores["offset in 1 mm"] < 0.8 * score


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"surface": np.zeros((5, 3))}, "polyline must have shape"),
        ({"surface": np.zeros((1, 2))}, "at least 2 vertices"),
        ({"surface": np.zeros((3, 2)), "faces": np.array([[0, 1, 2]])}, r"vertices must have shape \(V, 3\)"),
        ({"surface": np.zeros((3, 3)), "faces": np.array([[0, 1, 3]])}, "index the 3 vertices"),
        ({"surface": np.zeros((3, 2)), "weights": np.ones(2)}, r"shape \(3,\)"),
        ({"surface": np.zeros((3, 2)), "weights": -np.ones(3)}, ">= 0"),
        ({"surface": np.zeros((3, 2)), "weights": np.zeros(3)}, "zero size"),
        ({"surface": np.zeros((3, 2)), "step": 0.0}, "step must be a positive"),
        ({"surface": [[0.0, np.nan], [1.0, 1.0]]}, "NaN"),
    ],
)
def test_surface_likelihood_names_bad_input(kwargs: dict[str, object], message: str) -> None:
    fits = fusion.analyze(noisy_curve(), scale=1.5)
    surface = kwargs.pop("surface")
    with pytest.raises(ValueError, match=message):
        surface_likelihood(fits, surface, **kwargs)  # type: ignore[arg-type]


def test_dimension_must_match_the_fits(rng: np.random.Generator) -> None:
    fits = fusion.analyze(rng.normal(size=(50, 3)))
    with pytest.raises(ValueError, match="2-dimensional but the fits are 3-dimensional"):
        surface_likelihood(fits, np.zeros((4, 2)), weights=np.ones(4))
