from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fusion
from fusion.reference import reference_covariances, reference_spacing, reference_variation
from tests.utils.geometry import circle, random_rotation


def test_noise_free_plane_in_3d_has_zero_variation(rng: np.random.Generator) -> None:
    pts = np.c_[rng.random((800, 2)), np.zeros(800)] @ random_rotation(rng, 3).T
    fits = fusion.analyze(pts, scale=1.5)
    assert fits.variation.max() < 1e-9
    assert fits.confidence.min() > 1 - 1e-8
    # every normal is orthogonal to the plane's in-plane directions
    in_plane = pts[1:] - pts[:1]
    assert np.abs(in_plane @ fits.normals[0]).max() < 1e-9
    assert not fits.degenerate.any()


def test_noise_free_line_in_2d_has_zero_variation(rng: np.random.Generator) -> None:
    t = rng.random(300)
    pts = np.c_[t, 0.5 * t + 2.0]
    fits = fusion.analyze(pts, scale=2.0)
    assert fits.variation.max() < 1e-12
    expected_normal = np.array([-0.5, 1.0]) / np.hypot(0.5, 1.0)
    assert np.allclose(np.abs(fits.normals @ expected_normal), 1.0)


def test_isotropic_blob_variation_approaches_one_over_d(rng: np.random.Generator) -> None:
    for dim in (2, 3):
        pts = rng.normal(size=(3000, dim))
        small = fusion.analyze(pts, scale=1.0)
        large = fusion.analyze(pts, scale=4.0)
        # far from a surface: lambda is a large fraction of its maximum 1/d, and grows with the kernel
        assert np.median(large.variation) > 0.8 / dim
        assert np.median(large.variation) > np.median(small.variation)
        assert large.variation.max() <= 1.0 / dim + 1e-12


def test_variation_bounds_and_confidence_relation(rng: np.random.Generator) -> None:
    pts = rng.normal(size=(500, 3)) * [1.0, 1.0, 0.05]
    fits = fusion.analyze(pts)
    assert np.all((fits.variation >= 0) & (fits.variation <= 1 / 3))
    assert np.allclose(fits.confidence, 1 - 3 * fits.variation)
    assert np.allclose(np.linalg.norm(fits.normals, axis=1), 1.0)
    assert fits.sigma == pytest.approx(fits.scale * fits.spacing)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), factor=st.floats(0.01, 100.0), dim=st.sampled_from([2, 3]))
def test_variation_is_invariant_under_similarity_transforms(seed: int, factor: float, dim: int) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(200, dim)) * np.linspace(1.0, 0.2, dim)
    moved = factor * pts @ random_rotation(rng, dim).T + rng.normal(size=dim) * 10
    a = fusion.analyze(pts, scale=1.3)
    b = fusion.analyze(moved, scale=1.3)
    assert np.allclose(a.variation, b.variation, atol=1e-9)
    assert np.allclose(b.spacing, factor * a.spacing, rtol=1e-9)


def test_fast_path_equals_literal_reference(rng: np.random.Generator) -> None:
    for dim, count in ((2, 80), (3, 150)):
        pts = rng.normal(size=(count, dim))
        fits = fusion.analyze(pts, scale=1.7, k=6, cutoff=9.0)  # cutoff 9: truncation below 1e-30
        cov, sigma = reference_covariances(pts, scale=1.7, k=6)
        assert np.allclose(fits.spacing, reference_spacing(pts, k=6), rtol=1e-12)
        assert np.allclose(fits.sigma, sigma, rtol=1e-12)
        assert np.allclose(fits.C, cov, rtol=1e-10, atol=1e-14)
        assert np.allclose(fits.variation, reference_variation(cov), atol=1e-10)


def test_default_cutoff_is_close_to_untruncated(rng: np.random.Generator) -> None:
    pts = circle(200, rng)
    fits = fusion.analyze(pts, scale=2.0)
    cov, _ = reference_covariances(pts, scale=2.0, k=8)
    assert np.abs(fits.C - cov).max() < 1e-2 * np.abs(cov).max()


def test_noise_aware_covariance_matches_literal_eq8(rng: np.random.Generator) -> None:
    pts = rng.normal(size=(120, 3)) * [1, 1, 0.1]
    a = rng.normal(size=(120, 3, 3)) * 0.03
    omega = a @ a.transpose(0, 2, 1)
    fits = fusion.analyze(pts, scale=1.5, k=6, covariances=omega, cutoff=9.0)
    cov, _ = reference_covariances(pts, scale=1.5, k=6, covariances=omega)
    assert np.allclose(fits.C, cov, rtol=1e-10, atol=1e-14)
    assert fits.covariances is not None


def test_closed_form_eq8_agrees_with_monte_carlo(rng: np.random.Generator) -> None:
    """C-bar^xi_i is the mean of sum_j phi^xi_ij (p_ij + xi_ij)(p_ij + xi_ij)^T over noisy draws."""
    pts = circle(40, rng)
    omega = np.array([[2.0, 0.5], [0.5, 1.0]]) * 4e-4
    omegas = np.broadcast_to(omega, (40, 2, 2))
    fits = fusion.analyze(pts, scale=1.5, k=6, covariances=omegas, cutoff=9.0)
    _, sigma = reference_covariances(pts, scale=1.5, k=6)
    i = 7
    p_ij = pts[i] - pts  # (N, 2)
    tr = np.trace(omega)
    w = np.exp(-((p_ij**2).sum(1) + 2 * tr) / sigma[i] ** 2)
    w[i] = 0.0
    draws = 20000
    chol = np.linalg.cholesky(omega)
    xi = rng.normal(size=(draws, 40, 2)) @ chol.T
    noisy = p_ij[None] + (xi[:, i : i + 1, :] - xi)
    mc = np.einsum("j,sja,sjb->ab", w, noisy, noisy) / draws
    assert np.allclose(fits.C[i], mc, rtol=0.03, atol=0.03 * np.abs(mc).max())


def test_variation_rises_with_noise_level(rng: np.random.Generator) -> None:
    plane = np.c_[rng.random((600, 2)), np.zeros(600)]
    means = []
    for sd in (0.0, 0.005, 0.01, 0.02):
        omega = np.broadcast_to(np.eye(3) * sd**2, (600, 3, 3))
        means.append(float(np.mean(fusion.analyze(plane, scale=1.5, covariances=omega).variation)))
    assert means[0] < 1e-9
    assert all(b > a for a, b in itertools.pairwise(means))


def test_coincident_points_are_flagged_not_nan(rng: np.random.Generator) -> None:
    pts = np.vstack([np.zeros((12, 3)), rng.normal(size=(50, 3))])
    fits = fusion.analyze(pts)
    assert fits.degenerate[:12].all()
    assert fits.spacing[:12] == pytest.approx(0.0)
    assert fits.variation[:12] == pytest.approx(1 / 3)
    for array in (fits.C, fits.variation, fits.normals, fits.confidence, fits.sigma):
        assert np.isfinite(array).all()
    f, c = fusion.evaluate_maps(fits, rng.normal(size=(20, 3)))
    assert np.isfinite(f).all() and np.isfinite(c).all()


def test_line_in_3d_is_flagged_degenerate(rng: np.random.Generator) -> None:
    t = rng.random(100)
    pts = np.c_[t, 2 * t, -t]
    fits = fusion.analyze(pts, scale=2.0)
    assert fits.degenerate.all()
    assert np.isfinite(fits.normals).all()
    assert np.allclose(fits.normals @ np.array([1, 2, -1]), 0, atol=1e-6)


def test_scale_space_shares_spacing_and_orders_by_scale(rng: np.random.Generator) -> None:
    pts = circle(150, rng)
    levels = fusion.scale_space(pts, [0.5, 1.0, 4.0])
    assert [f.scale for f in levels] == [0.5, 1.0, 4.0]
    assert all(np.array_equal(levels[0].spacing, f.spacing) for f in levels)
    # larger kernels see more of the circle's curvature: variation grows with scale
    medians = [np.median(f.variation) for f in levels]
    assert medians[0] < medians[1] < medians[2]


def test_localfits_memory_is_under_300_bytes_per_point(rng: np.random.Generator) -> None:
    pts = rng.normal(size=(2000, 3))
    assert fusion.analyze(pts).nbytes / 2000 <= 300
    omega = np.broadcast_to(np.eye(3) * 1e-4, (2000, 3, 3))
    assert fusion.analyze(pts, covariances=omega).nbytes / 2000 <= 300


def _truncated_eq3(pts: np.ndarray, sigma: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Eq. 3 summed literally over every j with |p_i - p_j| <= r_i (the truncation analyze promises)."""
    diff = pts[:, None, :] - pts[None, :, :]
    dist = np.sqrt((diff**2).sum(-1))
    w = np.where(dist <= radius[:, None], np.exp(-(dist**2) / sigma[:, None] ** 2), 0.0)
    return np.einsum("ij,ija,ijb->iab", w, diff, diff)


def _relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float((np.abs(a - b).max(axis=(1, 2)) / np.abs(b).max(axis=(1, 2))).max())


@pytest.mark.shared_data
def test_compiled_pass_equals_literal_eq3_on_a_real_7scenes_frame(shared_data: Path) -> None:
    from ingest import frame_to_points, open_source

    frame = next(iter(open_source("dataset", path=shared_data / "7scenes-redkitchen-subset")))
    cloud = frame_to_points(frame).points
    pts = cloud[np.random.default_rng(3).choice(len(cloud), 2500, replace=False)]
    fits = fusion.analyze(pts, scale=1.0, k=8, cutoff=9.0)
    cov, sigma = reference_covariances(pts, scale=1.0, k=8)
    assert np.allclose(fits.spacing, reference_spacing(pts, k=8), rtol=1e-12)
    assert _relative_error(fits.C, cov) < 1e-9
    assert np.allclose(fits.variation, reference_variation(cov), atol=1e-9)
    # at the default cutoff the sum stops at 3 sigma_i, exactly where the literal truncated sum stops
    default = fusion.analyze(pts, scale=1.0, k=8)
    assert _relative_error(default.C, _truncated_eq3(pts, sigma, 3.0 * sigma)) < 1e-9


def test_compiled_pass_equals_literal_eq3_on_a_noisy_2d_curve(rng: np.random.Generator) -> None:
    pts = circle(700, rng) + rng.normal(scale=0.01, size=(700, 2))
    for scale, cutoff in ((1.0, 9.0), (2.5, 9.0), (1.5, 3.0)):
        fits = fusion.analyze(pts, scale=scale, k=8, cutoff=cutoff)
        cov, sigma = reference_covariances(pts, scale=scale, k=8)
        expected = cov if cutoff == 9.0 else _truncated_eq3(pts, sigma, cutoff * sigma)
        assert _relative_error(fits.C, expected) < 1e-9


def test_compiled_pass_equals_literal_eq8_on_a_noisy_3d_set(rng: np.random.Generator) -> None:
    pts = np.c_[rng.random((1500, 2)), 0.05 * np.sin(6 * rng.random(1500))] + rng.normal(scale=0.003, size=(1500, 3))
    a = rng.normal(size=(1500, 3, 3)) * 0.004
    omega = a @ a.transpose(0, 2, 1)
    fits = fusion.analyze(pts, scale=1.5, k=8, covariances=omega, cutoff=9.0)
    cov, _ = reference_covariances(pts, scale=1.5, k=8, covariances=omega)
    assert _relative_error(fits.C, cov) < 1e-9


def test_compiled_pass_is_exact_where_spacing_varies_by_orders_of_magnitude(rng: np.random.Generator) -> None:
    """Spacing from 1e-4 to 1 in one cloud (dense patches inside a sparse plane): every grid level is used."""
    patches = [c + s * rng.random((300, 3)) * [1, 1, 0.01] for c, s in ((0.0, 1e-2), (3.0, 1e-1), (6.0, 1.0))]
    sparse = np.c_[10 * rng.random((400, 2)), np.zeros(400)]
    pts = np.vstack([*patches, sparse])
    fits = fusion.analyze(pts, scale=1.2, k=6)
    assert fits.spacing.max() / fits.spacing.min() > 100
    cov, sigma = reference_covariances(pts, scale=1.2, k=6)
    assert np.allclose(fits.spacing, reference_spacing(pts, k=6), rtol=1e-12)
    assert _relative_error(fits.C, _truncated_eq3(pts, sigma, 3.0 * sigma)) < 1e-9
    wide = fusion.analyze(pts, scale=1.2, k=6, cutoff=12.0)
    assert _relative_error(wide.C, cov) < 1e-9


def test_compiled_pass_handles_higher_dimensions(rng: np.random.Generator) -> None:
    pts = rng.normal(size=(400, 4)) * [1.0, 1.0, 1.0, 0.1]
    fits = fusion.analyze(pts, scale=1.5, k=6, cutoff=9.0)
    cov, _ = reference_covariances(pts, scale=1.5, k=6)
    assert _relative_error(fits.C, cov) < 1e-9


def test_compiled_pass_is_exact_and_fast_with_far_outliers(rng: np.random.Generator) -> None:
    """Outliers 10 km away fall into the grids' edge cells: sums stay exact and the cells stay small."""
    surface = np.c_[rng.random((2400, 2)), 0.01 * rng.random(2400)]
    outliers = rng.normal(size=(5, 3)) * 1e4
    pts = np.vstack([surface, outliers])
    fits = fusion.analyze(pts, scale=1.0, k=8, cutoff=9.0)
    cov, _ = reference_covariances(pts, scale=1.0, k=8)
    assert np.allclose(fits.spacing, reference_spacing(pts, k=8), rtol=1e-12)
    assert _relative_error(fits.C, cov) < 1e-9
    big = np.vstack([np.c_[rng.random((200_000, 2)), 0.01 * rng.random(200_000)], outliers])
    start = time.perf_counter()
    fusion.analyze(big)
    assert time.perf_counter() - start < 20.0  # O(N^2) in one huge cell would take minutes
