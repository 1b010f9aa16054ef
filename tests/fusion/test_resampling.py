"""Sec. 6.1 / Fig. 8: re-sampling by confidence, with fits updated incrementally after every batch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import fusion
from fusion import IncrementalFits, downsample, upsample
from service.cli.paper_figures import curve_point, upsampling_steps


def _sphere(rng: np.random.Generator, n: int) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1)[:, None]


def _assert_same_fits(fits: fusion.LocalFits, scale: float) -> None:
    fresh = fusion.analyze(fits.points, scale=scale, k=fits.k, cutoff=fits.cutoff)
    np.testing.assert_allclose(fits.spacing, fresh.spacing, rtol=1e-12, atol=0)
    np.testing.assert_allclose(fits.sigma, fresh.sigma, rtol=1e-12, atol=0)
    np.testing.assert_allclose(fits.C, fresh.C, rtol=1e-9, atol=1e-12 * float(np.abs(fresh.C).max()))
    np.testing.assert_allclose(fits.variation, fresh.variation, atol=1e-10)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", fits.normals, fresh.normals)), 1.0, atol=1e-8)


def test_incremental_fits_equal_a_fresh_analysis_and_refit_only_near_the_changes(rng: np.random.Generator) -> None:
    points = _sphere(rng, 4000)
    state = IncrementalFits(points, scale=1.5)
    n = state.count
    for step in range(6):
        # A batch in one cap of the sphere: remove 10 points there, insert 10 new ones there.
        centre = _sphere(rng, 1)[0]
        near = np.flatnonzero(state.points @ centre > 0.995)
        new = _sphere(rng, 400)
        new = new[new @ centre > 0.995][:10]
        refitted = state.apply(remove=near[:10], insert=new)
        assert 0 < refitted < 0.1 * n, step
        _assert_same_fits(state.fits(), 1.5)
    far = state.fits()
    # Samples far from every change kept their fits bit for bit: nothing there was recomputed.
    assert state.apply() == 0
    np.testing.assert_array_equal(state.fits().C, far.C)


def test_incremental_fits_reject_bad_batches(rng: np.random.Generator) -> None:
    state = IncrementalFits(_sphere(rng, 50))
    with pytest.raises(ValueError, match=r"outside 0\.\.49"):
        state.apply(remove=[50])
    with pytest.raises(ValueError, match=r"shape \(M, 3\)"):
        state.apply(insert=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="k \\+ 1 = 9 points must remain"):
        state.apply(remove=np.arange(45))
    with pytest.raises(ValueError, match="NaN"):
        state.apply(insert=[[np.nan, 0.0, 0.0]])


def _ellipse(count: int) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, count, endpoint=False)
    return np.column_stack([2.0 * np.cos(t), 0.5 * np.sin(t)])


def test_downsample_keeps_points_where_the_curvature_is_high() -> None:
    dense = _ellipse(800)
    result = downsample(dense, target=200, scale=1.5, batch=4)
    assert len(result.points) == 200
    # A subset of the input, in input order.
    _, source = cKDTree(dense).query(result.points)
    assert np.all(np.diff(source) > 0) and np.allclose(dense[source], result.points)
    # The ends of the ellipse (curvature 8) keep far more points than its flat middle (curvature 1/8).
    ends = np.abs(result.points[:, 0]) > 1.8
    middle = np.abs(result.points[:, 0]) < 0.5
    arc_ends = np.abs(dense[:, 0]) > 1.8
    arc_middle = np.abs(dense[:, 0]) < 0.5
    assert ends.sum() / arc_ends.sum() > 4 * middle.sum() / arc_middle.sum()
    _assert_same_fits(result.fits, 1.5)
    # Each batch refitted a small share of the points, not all of them.
    assert max(s.refitted for s in result.steps) < 0.15 * len(dense)
    assert result.refitted < 0.2 * len(result.steps) * len(dense)


def test_downsample_respects_the_error_bound() -> None:
    dense = _ellipse(800)
    start = fusion.analyze(dense, scale=1.5).variation.max()
    bound = 0.01
    result = downsample(dense, max_variation=bound, scale=1.5)
    assert 100 < len(result.points) < 400
    assert result.fits.variation.max() <= max(bound, start) + 1e-12
    # With a bound it removes fewer points than to a target far below what the bound allows.
    tight = downsample(dense, max_variation=bound / 4, scale=1.5)
    assert len(tight.points) > len(result.points)
    _assert_same_fits(result.fits, 1.5)


def test_upsample_concentrates_points_where_two_sheets_come_close(tmp_path: Path) -> None:
    # Two straight sheets (no curvature anywhere), 0.05 apart at x = 0 and 0.55 apart at x = 2.
    x = np.arange(0.0, 2.0 + 1e-9, 0.05)
    lower = np.column_stack([x, np.zeros_like(x)])
    upper = np.column_stack([x, 0.05 + 0.25 * x])
    start = np.concatenate([lower, upper])
    result = upsample(start, target=3 * len(start), scale=1.5)
    pts = result.points
    assert len(pts) == 3 * len(start)
    # The new points stay on their sheets (the Hermite midpoint of two straight fits is the midpoint).
    off = np.minimum(np.abs(pts[:, 1]), np.abs(pts[:, 1] - 0.05 - 0.25 * pts[:, 0]))
    assert off.max() < 2e-3  # a midpoint across the gap would be 0.025 off
    # Where the sheets are far apart each kernel sees one straight sheet: lambda there is rounding noise (~1e-16),
    # so the order in which those points are refined is arbitrary. Measured: 77 points near, 33 far (2.3x); the
    # bound leaves room for the rounding of another summation order (the compiled pass of issue 16 changed it).
    near, far = pts[:, 0] < 0.5, pts[:, 0] > 1.5
    assert near.sum() > 2.0 * far.sum()
    counts, edges = np.histogram(pts[:, 0], bins=8, range=(0.0, 2.0))
    assert counts[:4].min() > 1.8 * counts[-2:].max()  # densest where the sheets are closest
    _assert_same_fits(result.fits, 1.5)
    assert max(s.refitted for s in result.steps) < len(pts)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(6, 4))
    axes[0].scatter(pts[:, 0], pts[:, 1], s=4, c=result.fits.variation, cmap="jet")
    axes[0].set_title("up-sampled two sheets (colour: lambda)")
    axes[1].bar(0.5 * (edges[1:] + edges[:-1]), counts, width=0.2)
    axes[1].set_title("samples per x bin: densest where the sheets are closest")
    path = tmp_path / "two-sheets.png"
    fig.savefig(path, dpi=60)
    plt.close(fig)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_upsample_projects_new_points_onto_the_local_fits() -> None:
    t = np.linspace(0, 2 * np.pi, 30, endpoint=False)
    circle = np.column_stack([np.cos(t), np.sin(t)])
    result = upsample(circle, target=120, scale=1.5)
    radial = np.abs(np.linalg.norm(result.points, axis=1) - 1.0)
    chord = 1.0 - np.cos(np.pi / 30)  # how far inside the first chords' midpoints lie
    assert radial.max() < chord / 2
    # A given surface replaces the local fits: here the exact circle.
    exact = upsample(circle, target=120, scale=1.5, project=lambda x: x / np.linalg.norm(x, axis=1)[:, None])
    assert np.abs(np.linalg.norm(exact.points, axis=1) - 1.0).max() < 1e-12


def test_upsample_to_an_error_bound_lowers_every_variation() -> None:
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    start = np.column_stack([2.0 * np.cos(t), 0.5 * np.sin(t)])
    before = fusion.analyze(start, scale=1.5).variation.max()
    seen: list[float] = []
    result = upsample(start, max_variation=0.02, scale=1.5, min_spacing=0.005, progress=seen.append)
    assert before > 0.05
    # progress before every batch (a job is cancelled at a report), moving forward only, 1 at the end
    assert len(seen) >= len(result.steps) + 1 and seen[0] == 0.0 and seen[-1] == 1.0
    assert np.all(np.diff(seen) >= 0)
    assert result.fits.variation.max() <= 0.02
    assert len(result.points) > len(start)
    # The default floor on the spacing (a quarter of the smallest eta_i) ends the insertion earlier.
    floored = upsample(start, max_variation=0.02, scale=1.5)
    assert len(start) < len(floored.points) < len(result.points)
    assert np.linalg.norm(np.diff(floored.points, axis=0), axis=1).min() > 0


def test_fig8_sequence_gains_samples_at_the_waist() -> None:
    steps = upsampling_steps()
    assert [f.count for f in steps] == [40, 64, 102, 163]
    dense = curve_point(np.linspace(0, 2 * np.pi, 20000, endpoint=False))
    length = np.linalg.norm(np.diff(np.concatenate([dense, dense[:1]]), axis=0), axis=1)
    final = steps[-1].points
    owner = cKDTree(dense).query(final)[1]
    assert np.abs(np.linalg.norm(final - dense[owner], axis=1)).max() < 1e-3  # on the given curve

    def density(region: np.ndarray) -> float:
        return float(region[owner].sum() / length[region].sum())

    waist = np.abs(dense[:, 0]) < 0.3  # the two sheets 0.44 apart
    flanks = (np.abs(dense[:, 0]) > 0.4) & (np.abs(dense[:, 0]) < 1.0)  # the sheets 0.5 to 0.9 apart
    owner_start = cKDTree(dense).query(steps[0].points)[1]
    start_waist = float(waist[owner_start].sum() / length[waist].sum())
    start_flanks = float(flanks[owner_start].sum() / length[flanks].sum())
    assert abs(start_waist / start_flanks - 1) < 0.05  # evenly spaced in t: about the same density at first
    assert density(waist) > 1.2 * density(flanks)  # the waist gains more
    # Each step lowers the largest surface variation.
    assert steps[-1].variation.max() < steps[0].variation.max()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({}, "give a target count"),
        ({"target": 5}, "at least k \\+ 1 = 9"),
        ({"target": 900}, "use upsample"),
        ({"max_variation": 0.6}, "at most 1/d"),
        ({"target": 50, "batch": 0}, "batch must be a positive integer"),
    ],
)
def test_downsample_names_bad_arguments(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        downsample(_ellipse(100), **kwargs)  # type: ignore[arg-type]


def test_upsample_names_bad_arguments() -> None:
    with pytest.raises(ValueError, match="use downsample"):
        upsample(_ellipse(100), target=50)
    with pytest.raises(ValueError, match="project must return finite points of shape"):
        upsample(_ellipse(100), target=120, project=lambda x: x[:, :1])
    with pytest.raises(ValueError, match="2D or 3D"):
        upsample(np.random.default_rng(0).normal(size=(50, 4)), target=60)
