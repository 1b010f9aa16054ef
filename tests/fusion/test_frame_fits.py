"""grid_fits: lambda_i of Eq. 3 on image windows, against Eq. 3 written out in numpy on the same windows."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.frame_fits import NO_FIT, grid_fits
from fusion.reference import reference_variation
from ingest import DepthFrame, open_source
from ingest.backprojection import pixel_rays
from ingest.sample_data import DEFAULT_RECORDING, sample_path


def literal_variation(
    points: np.ndarray, sigma: np.ndarray, pixels: np.ndarray, *, radius: int
) -> tuple[np.ndarray, np.ndarray]:
    """lambda_i (Sec. 3.2) of C_i = sum_j exp(-|p_ij|^2 / sigma_i^2) p_ij p_ij^T (Eqs. 3, 11) over the window's
    points within 3 sigma_i, and that neighbour count, for the given flat pixels; one pixel at a time."""
    _, width, _ = points.shape
    cov = np.zeros((len(pixels), 3, 3))
    counts = np.zeros(len(pixels), dtype=int)
    for k, pixel in enumerate(pixels):
        row, col = divmod(int(pixel), width)
        window = points[max(row - radius, 0) : row + radius + 1, max(col - radius, 0) : col + radius + 1]
        diff = window.reshape(-1, 3) - points[row, col]
        diff = diff[np.isfinite(diff).all(axis=1)]
        d2 = (diff**2).sum(axis=1)
        keep = (d2 > 0) & (d2 <= 9 * sigma[row, col] ** 2)
        w = np.exp(-d2[keep] / sigma[row, col] ** 2)
        cov[k] = np.einsum("j,ja,jb->ab", w, diff[keep], diff[keep])
        counts[k] = keep.sum()
    variation = np.full(len(pixels), NO_FIT)
    variation[counts > 0] = reference_variation(cov[counts > 0])
    return variation, counts


@pytest.fixture(scope="module")
def kitchen_camera_points() -> tuple[np.ndarray, np.ndarray]:
    """The shipped recording's first frame in its camera frame (H, W, 3), NaN without depth, and its
    per-pixel footprint z / f (m)."""
    frame = next(iter(open_source("recording", path=sample_path(DEFAULT_RECORDING))))
    assert isinstance(frame, DepthFrame)
    height, width = frame.depth.shape
    x, y = pixel_rays(height=height, width=width, K=frame.K, distortion=frame.distortion)
    z = frame.depth.astype(np.float64)
    z[~(z > 0)] = np.nan
    return np.stack([x * z, y * z, z], axis=-1), z / frame.K[0, 0]


@pytest.mark.parametrize("radius, kernel_px", [(2, 2.0), (1, 1.0), (3, 1.5)])
def test_real_frame_matches_literal_eq3_on_the_same_windows(
    kitchen_camera_points: tuple[np.ndarray, np.ndarray], rng: np.random.Generator, radius: int, kernel_px: float
) -> None:
    points, footprint = kitchen_camera_points
    sigma = kernel_px * np.where(np.isfinite(footprint), footprint, 1.0)
    fits = grid_fits(points, sigma_m=sigma, radius_px=radius, min_neighbours=1)
    valid = np.flatnonzero(np.isfinite(points[:, :, 2]).ravel())
    pixels = rng.choice(valid, 3000, replace=False)
    expected, counts = literal_variation(points, sigma, pixels, radius=radius)
    got = fits.variation.ravel()[pixels]
    assert np.array_equal(fits.neighbours.ravel()[pixels], counts)
    fitted = counts >= 1
    assert fitted.mean() > 0.95
    assert np.abs(got[fitted] - expected[fitted]).max() < 2e-5  # float32 window sums
    assert np.isnan(fits.variation.ravel()[~np.isfinite(points[:, :, 2]).ravel()]).all()
    assert np.ptp(expected[fitted]) > 0.2  # the frame has flat and curved places: the comparison has teeth


def test_scattered_points_match_literal_eq3_where_lambda_min_is_nearly_repeated(rng: np.random.Generator) -> None:
    """Points scattered in all three directions: lambda_min close to the others, where Newton's iteration
    hands over to the closed form."""
    points = rng.normal(scale=2e-3, size=(40, 50, 3)) + np.array([0.0, 0.0, 1.0])
    points[rng.random((40, 50)) < 0.2] = np.nan
    sigma = np.full((40, 50), 4e-3)
    fits = grid_fits(points, sigma_m=sigma, radius_px=2, min_neighbours=1)
    pixels = np.flatnonzero(np.isfinite(points[:, :, 2]).ravel())
    expected, counts = literal_variation(points, sigma, pixels, radius=2)
    assert np.array_equal(fits.neighbours.ravel()[pixels], counts)
    assert np.abs(fits.variation.ravel()[pixels] - expected).max() < 2e-5
    assert np.median(expected) > 0.1


def test_noisy_plane_has_the_expected_lambda(rng: np.random.Generator) -> None:
    """A frontal plane sampled on a 1 mm grid with noise s along its normal: E[C_i] = sum_j w_ij (t_ij t_ij^T
    + 2 s^2 n n^T) (tangential offsets t_ij; the weights at the noise-free distances, as in Eq. 7's
    approximation), whose lambda is 2 s^2 W / (sum_j w_ij |t_ij|^2 + 2 s^2 W), W = sum_j w_ij."""
    spacing, noise, sigma, radius = 1e-3, 1e-4, 2e-3, 2
    height, width = 200, 240
    u, v = np.meshgrid(np.arange(width) * spacing, np.arange(height) * spacing)
    points = np.stack([u, v, 1.0 + noise * rng.standard_normal((height, width))], axis=-1)
    fits = grid_fits(points, sigma_m=sigma, radius_px=radius)
    offsets = np.array([(a, b) for a in range(-radius, radius + 1) for b in range(-radius, radius + 1) if a or b])
    t2 = (offsets**2).sum(axis=1) * spacing**2
    w = np.exp(-t2 / sigma**2)
    expected = 2 * noise**2 * w.sum() / ((w * t2).sum() + 2 * noise**2 * w.sum())
    inner = fits.variation[radius:-radius, radius:-radius]
    assert np.all(fits.neighbours[radius:-radius, radius:-radius] == len(offsets))
    # the smallest eigenvalue of a sample matrix sits a little below that of its expectation (5% here)
    assert 0.9 * expected < inner.mean() < 1.01 * expected
    clean = grid_fits(points * [1, 1, 0] + [0, 0, 1], sigma_m=sigma, radius_px=radius)
    assert np.abs(clean.variation).max() < 1e-7


def test_too_few_neighbours_and_invalid_pixels(rng: np.random.Generator) -> None:
    u, v = np.meshgrid(np.arange(20) * 1e-3, np.arange(10) * 1e-3)
    points = np.stack([u, v, np.ones_like(u)], axis=-1)
    points[:, 10:] = np.nan
    points[5, 15] = [15e-3, 5e-3, 1.0]  # an isolated pixel among holes
    points[2, 3, 2] = 1.5  # a flying pixel 0.5 m behind its neighbours: beyond 3 sigma of all of them
    fits = grid_fits(points, sigma_m=2e-3, radius_px=2, min_neighbours=4)
    assert np.isnan(fits.variation[0, 12]) and fits.neighbours[0, 12] == 0
    assert fits.variation[5, 15] == NO_FIT and fits.neighbours[5, 15] == 0 and fits.confidence[5, 15] == 0
    assert fits.variation[2, 3] == NO_FIT and fits.neighbours[2, 3] == 0
    assert fits.neighbours[2, 4] == 23 and fits.variation[2, 4] < 1e-7  # the flyer is not its neighbour
    with pytest.raises(ValueError, match="sigma_m"):
        grid_fits(points, sigma_m=0.0)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        grid_fits(points[:, :, :2], sigma_m=1e-3)
    with pytest.raises(ValueError, match="radius_px"):
        grid_fits(points, sigma_m=1e-3, radius_px=0)
