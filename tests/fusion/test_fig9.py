"""Sec. 6.2 / Fig. 9: merging scans with fidelity weights and the [AA03] WLS reconstruction."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from fusion.reconstruction import distance_to_mesh, fuse_scans, merge_scans, wls_project
from tests.utils.geometry import random_rotation

ROOT = Path(__file__).resolve().parents[2]
SCANNER_VARIANCE = 4e-8  # (0.2 mm)^2 per axis


def _plane(rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    return np.column_stack([rng.random((n, 2)) * 0.1, np.zeros(n)])


def test_points_near_a_plane_land_on_it(rng: np.random.Generator) -> None:
    samples = _plane(rng)
    queries = _plane(rng, 300) * np.array([0.5, 0.5, 0]) + np.array([0.025, 0.025, 0])
    queries[:, 2] = rng.normal(scale=0.002, size=300)
    out = wls_project(queries, samples, kernel_width=0.005)
    assert np.abs(out[:, 2]).max() < 1e-12
    assert np.allclose(out[:, :2], queries[:, :2], atol=1e-12)  # straight down the normal


def test_given_normals_need_no_orientation(rng: np.random.Generator) -> None:
    samples = _plane(rng)
    normals = np.zeros_like(samples)
    normals[:, 2] = rng.choice([-3.0, 2.0], size=len(samples))  # flipped and not unit
    queries = np.column_stack([rng.random((100, 2)) * 0.05 + 0.025, rng.normal(scale=0.002, size=100)])
    out = wls_project(queries, samples, normals=normals, kernel_width=0.005)
    assert np.abs(out[:, 2]).max() < 1e-12


def test_sphere_projection_is_close_and_equivariant(rng: np.random.Generator) -> None:
    directions = rng.normal(size=(20000, 3))
    samples = directions / np.linalg.norm(directions, axis=1)[:, None]
    queries = samples[:500] * (1 + rng.normal(scale=0.01, size=(500, 1)))
    out = wls_project(queries, samples, kernel_width=0.05)
    radius_error = np.abs(np.linalg.norm(out, axis=1) - 1)
    assert radius_error.max() < 2e-3 < np.abs(np.linalg.norm(queries, axis=1) - 1).max()
    rotation, shift = random_rotation(rng, 3), np.array([5.0, -2.0, 0.5])
    moved = wls_project(queries @ rotation.T + shift, samples @ rotation.T + shift, kernel_width=0.05)
    assert np.allclose(moved, out @ rotation.T + shift, atol=1e-9)


def test_weights_zero_samples_are_ignored_and_scale_does_not_matter(rng: np.random.Generator) -> None:
    samples = _plane(rng)
    outliers = rng.normal(scale=0.003, size=(500, 3)) + np.array([0.05, 0.05, 0.004])
    queries = np.column_stack([rng.random((200, 2)) * 0.04 + 0.03, rng.normal(scale=0.001, size=200)])
    both = np.concatenate([samples, outliers])
    weights = np.concatenate([np.ones(len(samples)), np.zeros(len(outliers))])
    alone = wls_project(queries, samples, kernel_width=0.004)
    assert np.allclose(wls_project(queries, both, weights=weights, kernel_width=0.004), alone, atol=1e-12)
    assert np.allclose(wls_project(queries, both, weights=7 * weights, kernel_width=0.004), alone, atol=1e-12)
    assert np.abs(wls_project(queries, both, kernel_width=0.004)[:, 2]).max() > 1e-4  # they matter unweighted


def test_points_without_support_stay(rng: np.random.Generator) -> None:
    far = np.array([[10.0, 10.0, 10.0]])
    assert np.array_equal(wls_project(far, _plane(rng), kernel_width=0.01), far)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"kernel_width": 0.0}, "kernel_width"),
        ({"iterations": 0}, "iterations"),
        ({"weights": -np.ones(100)}, ">= 0"),
        ({"weights": np.zeros(100)}, "all zero"),
        ({"weights": np.ones(99)}, "shape"),
        ({"normals": np.zeros((100, 3))}, "non-zero"),
        ({"normals": np.ones((100, 2))}, "normals"),
        ({"samples": np.ones((100, 2))}, "shape"),
        ({"points": np.full((3, 3), np.nan)}, "NaN"),
    ],
)
def test_wls_project_rejects_bad_input(change: dict[str, object], message: str) -> None:
    args: dict[str, object] = {"points": np.zeros((3, 3)), "samples": np.random.default_rng(1).random((100, 3))}
    args["kernel_width"] = 0.1
    args.update(change)
    with pytest.raises(ValueError, match=message):
        wls_project(**args)  # type: ignore[arg-type]


def test_distance_to_mesh_matches_the_closest_point_regions() -> None:
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    points = np.array([[0.2, 0.2, 0.5], [0.5, 0.5, -0.3], [-1, -1, 0], [2, 0.5, 0], [0.5, 2, 1], [0.5, -0.5, 0]])
    expected = [0.5, 0.3, np.sqrt(2), 1.0, np.sqrt(2), 0.5]
    assert np.allclose(distance_to_mesh(points, vertices, faces), expected)
    with pytest.raises(ValueError, match="faces"):
        distance_to_mesh(points, vertices, np.array([[0, 1, 4]]))


def _two_noisy_caps(rng: np.random.Generator, *, n: int = 5000, sigma: float = 0.002, radius: float = 0.03) -> tuple:
    """Two scans of the same spherical cap, each with strong noise on a different half (x > 0, x < 0)."""
    scans, corrupted = [], []
    for side in (1.0, -1.0):
        v = rng.normal(size=(n, 3))
        v = radius * v / np.linalg.norm(v, axis=1)[:, None]
        v[:, 2] = np.abs(v[:, 2])
        v += rng.normal(scale=SCANNER_VARIANCE**0.5, size=v.shape)
        mask = side * v[:, 0] > 0
        v[mask] += rng.normal(scale=sigma, size=(int(mask.sum()), 3))
        scans.append((v, np.tile(np.eye(3) * SCANNER_VARIANCE, (n, 1, 1))))
        corrupted.append(mask)
    return scans, np.concatenate(corrupted)


def test_merge_scans_fields_and_weights(rng: np.random.Generator) -> None:
    scans, corrupted = _two_noisy_caps(rng, n=1500)
    merged = merge_scans(scans, scale=1.0)
    assert merged.points.shape == (3000, 3) and len(merged) == 3000
    assert np.array_equal(merged.scan, np.repeat([0, 1], 1500))
    assert np.array_equal(merged.fidelity, merged.confidence)
    assert merged.covariances is not None and merged.covariances.shape == (3000, 3, 3)
    # The confidence of each scan drops where it is noisy although Omega does not say so (Sec. 3.2).
    assert np.median(merged.confidence[corrupted]) < 0.7 * np.median(merged.confidence[~corrupted])
    assert np.array_equal(merge_scans(scans, fidelity=False).fidelity, np.ones(3000))
    inverse = merge_scans(scans, scale=1.0, inverse_variance=True)
    assert np.allclose(inverse.fidelity, merged.confidence * 1e-6 / SCANNER_VARIANCE)
    with pytest.raises(ValueError, match="inverse_variance needs covariances"):
        merge_scans([(s[0], None) for s in scans], inverse_variance=True)
    with pytest.raises(ValueError, match="every scan has covariances or none"):
        merge_scans([scans[0], (scans[1][0], None)])
    with pytest.raises(ValueError, match="at least one"):
        merge_scans([])


def test_fuse_scans_gives_a_snapshot(rng: np.random.Generator) -> None:
    scans, _ = _two_noisy_caps(rng, n=1500)
    weighted = fuse_scans(scans, voxel_size=0.002, scale=1.0)
    plain = fuse_scans(scans, voxel_size=0.002, fidelity=False, scale=1.0)
    assert len(weighted) == len(plain) > 100
    assert np.array_equal(plain.fidelity, plain.count.astype(np.float64))  # weight 1 per observation
    assert (weighted.fidelity <= weighted.count * 1e-6 / SCANNER_VARIANCE + 1e-9).all()  # c <= 1
    with pytest.raises(ValueError, match="needs covariances"):
        fuse_scans([(s[0], None) for s in scans], voxel_size=0.002)


def test_fig9_synthetic_fidelity_weights_lower_the_error(rng: np.random.Generator) -> None:
    """Fig. 9's claim on a synthetic cap (runs without shared data): same kernel, lower error with weights."""
    radius, h = 0.03, 0.002
    scans, corrupted = _two_noisy_caps(rng, radius=radius)
    merged = merge_scans(scans, scale=1.0)
    errors = {}
    for name, weights in (("without", None), ("with", merged.fidelity)):
        out = wls_project(merged.points, merged.points, weights=weights, kernel_width=h)
        errors[name] = np.abs(np.linalg.norm(out, axis=1) - radius)
    for statistic in (np.median, lambda d: np.sqrt(np.mean(d**2))):
        assert statistic(errors["with"]) < statistic(errors["without"])
        assert statistic(errors["with"][corrupted]) < statistic(errors["without"][corrupted])


def _fig9_module() -> ModuleType:
    name = "fig9_bunny_under_test"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / "fig9_bunny.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.mark.shared_data
def test_fig9_bunny_fidelity_weights_lower_the_error(shared_data: Path) -> None:
    """The real-data Fig. 9 of benchmarks/fig9_bunny.py (its defaults): bun000 + bun045, 2 mm noise on
    different halves of the overlap, h = 2 mm: median and RMS distance to bun_zipper.ply drop with weights."""
    fig9 = _fig9_module()
    setup = fig9.prepare(shared_data)
    weighted = fig9.merge(setup, "confidence")
    bad = setup.corrupted_all
    assert 0.2 < bad.mean() < 0.6
    assert np.median(weighted.confidence[bad]) < 0.6 * np.median(weighted.confidence[~bad])
    results = {}
    for name, weights in (("without", None), ("with", weighted.fidelity)):
        results[name] = fig9.reconstruct(
            setup, weighted, label=name, kernel_width=fig9.SMALL_H, weights=weights, surface=False
        ).distance
    assert np.median(results["with"]) < np.median(results["without"])
    rms = {name: np.sqrt(np.mean(d**2)) for name, d in results.items()}
    raw = distance_to_mesh(weighted.points, setup.vertices, setup.faces)
    assert rms["with"] < rms["without"] < np.sqrt(np.mean(raw**2))
