from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fusion
from fusion.reference import reference_covariances, reference_maps
from tests.utils.geometry import circle, random_rotation


def test_likelihood_is_higher_on_a_sampled_circle_than_off_it(rng: np.random.Generator) -> None:
    pts = circle(120, rng)
    fits = fusion.analyze(pts, scale=1.5)
    spacing = float(np.median(fits.spacing))
    angles = np.linspace(0, 2 * np.pi, 90, endpoint=False) + 0.013
    on = np.c_[np.cos(angles), np.sin(angles)]
    for radius in (1 - 3 * spacing, 1 + 3 * spacing):
        off = radius * on
        assert np.median(fusion.likelihood_map(fits, on)) > 5 * np.median(fusion.likelihood_map(fits, off))
    assert fusion.likelihood_map(fits, np.zeros((1, 2)))[0] < 1e-6  # the centre is far from every sample


def test_fast_maps_equal_literal_reference(rng: np.random.Generator) -> None:
    for dim, count in ((2, 70), (3, 120)):
        pts = rng.normal(size=(count, dim)) * np.linspace(1.0, 0.3, dim)
        fits = fusion.analyze(pts, scale=1.4, k=6, cutoff=9.0)
        cov, sigma = reference_covariances(pts, scale=1.4, k=6)
        x = np.vstack([rng.normal(size=(60, dim)), pts[:5]])  # include x = p_i exactly
        f, c = fusion.evaluate_maps(fits, x)
        f_ref, c_ref = reference_maps(pts, cov, sigma, x)
        assert np.allclose(f, f_ref, rtol=1e-9, atol=1e-14)
        assert np.allclose(c, c_ref, rtol=1e-9, atol=1e-14)
        assert np.array_equal(fusion.likelihood_map(fits, x), f)
        assert np.array_equal(fusion.confidence_map(fits, x), c)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), factor=st.floats(0.05, 20.0), dim=st.sampled_from([2, 3]))
def test_maps_are_invariant_under_similarity_transforms(seed: int, factor: float, dim: int) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(150, dim)) * np.linspace(1.0, 0.1, dim)
    x = rng.normal(size=(40, dim))
    rot, shift = random_rotation(rng, dim), rng.normal(size=dim) * 5
    move = lambda a: factor * a @ rot.T + shift  # noqa: E731
    a = fusion.analyze(pts)
    b = fusion.analyze(move(pts))
    f_a, c_a = fusion.evaluate_maps(a, x)
    f_b, c_b = fusion.evaluate_maps(b, move(x))
    # F_i is scale-free (q^T C q / c_i) and phi depends on |x - p| / sigma only
    assert np.allclose(f_a, f_b, rtol=1e-7, atol=1e-12)
    assert np.allclose(c_a, c_b, rtol=1e-7, atol=1e-12)


def test_confidence_map_is_low_on_a_plane_and_high_in_a_blob(rng: np.random.Generator) -> None:
    plane = np.c_[rng.random((500, 2)), np.zeros(500)]
    blob = rng.normal(size=(500, 3)) * 0.1 + [3.0, 3.0, 0.0]
    fits = fusion.analyze(np.vstack([plane, blob]))
    on_plane = fusion.confidence_map(fits, plane[::10])
    in_blob = fusion.confidence_map(fits, blob[::10])
    assert on_plane.max() < 1e-9  # perfect fits: lambda = 0
    assert np.median(in_blob) > 0.05  # C_P large = low confidence


def _monte_carlo_maps(
    pts: np.ndarray, fits: fusion.LocalFits, omega: np.ndarray, x: np.ndarray, rng: np.random.Generator, draws: int
) -> tuple[np.ndarray, np.ndarray]:
    """E over xi ~ N(0, Omega_i) of sum_i F^xi_i(x; p_i + xi_i) phi_i and lambda_i phi_i, with C-bar fixed."""
    d = pts.shape[1]
    sphere = {2: 2 * np.pi, 3: 4 * np.pi}[d]
    c_norm = (sphere / d) * np.trace(fits.C, axis1=1, axis2=2)
    chol = np.linalg.cholesky(omega)
    f_sum = np.zeros(len(x))
    c_sum = np.zeros(len(x))
    for _ in range(draws):
        noisy = pts + np.einsum("nab,nb->na", chol, rng.normal(size=pts.shape))
        off = x[:, None, :] - noisy[None]
        r2 = (off**2).sum(-1)
        quad = np.einsum("mna,nab,mnb->mn", off, fits.C, off) / r2 / c_norm
        phi = np.exp(-r2 / fits.sigma**2)
        f_sum += (quad * phi).sum(1)
        c_sum += (fits.variation * phi).sum(1)
    return f_sum / draws, c_sum / draws


def test_expected_maps_agree_with_monte_carlo(rng: np.random.Generator) -> None:
    pts = circle(60, rng)
    base = np.array([[1.5, 0.4], [0.4, 0.6]]) * 5e-4  # noise sd up to a third of sigma_i
    omega = np.stack([base * (1 + (i % 3)) for i in range(60)])
    fits = fusion.analyze(pts, scale=1.5, covariances=omega)
    angles = rng.random(25) * 2 * np.pi
    x = (1 + rng.normal(size=25)[:, None] * 0.05) * np.c_[np.cos(angles), np.sin(angles)]
    f, c = fusion.evaluate_maps(fits, x)
    f_mc, c_mc = _monte_carlo_maps(pts, fits, omega, x, rng, draws=4000)
    assert np.abs(f - f_mc).max() < 0.05 * f_mc.max()
    assert np.abs(c - c_mc).max() < 0.02 * c_mc.max()
    # the noise model changes the map: it is not the noise-free one
    f_plain = fusion.likelihood_map(fusion.analyze(pts, scale=1.5), x)
    assert np.abs(f_plain - f).max() > 0.1 * f.max()


def test_grid_and_plane_helpers_sample_the_maps(rng: np.random.Generator) -> None:
    pts = np.c_[rng.random((400, 2)) - 0.5, np.zeros(400)]
    fits = fusion.analyze(pts, scale=1.5)
    grid = fusion.maps_on_grid(fits, lower=[-0.5, -0.5, -0.1], upper=[0.5, 0.5, 0.1], resolution=(8, 8, 5))
    assert grid.points.shape == (8, 8, 5, 3) and grid.likelihood.shape == (8, 8, 5)
    # the middle z layer (z = 0) holds the plane: highest likelihood there
    per_layer = grid.likelihood.mean(axis=(0, 1))
    assert int(np.argmax(per_layer)) == 2
    # a vertical slice through the plane: the likelihood peaks on the row where z = 0
    sl = fusion.maps_on_plane(fits, origin=[0, 0, 0], normal=[1, 0, 0], extent=0.4, resolution=(33, 33), up=[0, 0, 1])
    assert sl.likelihood.shape == (33, 33)
    assert np.allclose(sl.points[:, :, 0], 0.0)
    peak_row = int(np.argmax(sl.likelihood.mean(axis=1)))
    assert abs(sl.points[peak_row, 0, 2]) < 0.4 / 33


def test_each_estimate_integrates_to_one_over_the_sphere_of_directions(rng: np.random.Generator) -> None:
    """c_i is the exact sphere integral of q^T C_i q (Eq. 4): the mean of F_i over directions is 1/|S^{d-1}|."""
    from dataclasses import replace

    for dim, sphere in ((2, 2 * np.pi), (3, 4 * np.pi)):
        pts = rng.normal(size=(200, dim)) * np.linspace(1.0, 0.2, dim)
        fits = fusion.analyze(pts, scale=2.0)
        i = 0
        one = replace(fits, points=fits.points[i : i + 1], spacing=fits.spacing[i : i + 1],
                      sigma=fits.sigma[i : i + 1], C=fits.C[i : i + 1], variation=fits.variation[i : i + 1],
                      normals=fits.normals[i : i + 1], confidence=fits.confidence[i : i + 1],
                      degenerate=fits.degenerate[i : i + 1])  # fmt: skip
        directions = rng.normal(size=(20000, dim))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        r = 0.1 * float(fits.sigma[i])
        values = fusion.likelihood_map(one, pts[i] + r * directions) / np.exp(-((r / fits.sigma[i]) ** 2))
        assert values.mean() * sphere == pytest.approx(1.0, rel=0.02)
