from __future__ import annotations

import numpy as np
import pytest

import fusion


@pytest.fixture
def cloud(rng: np.random.Generator) -> np.ndarray:
    return rng.normal(size=(50, 3))


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: np.vstack([p, [[np.nan, 0, 0]]]), "NaN or inf in 1 row"),
        (lambda p: np.vstack([p, [[np.inf, 0, 0]]]), "NaN or inf"),
        (lambda p: p[:, 0], r"shape \(N, d\)"),
        (lambda p: p[:, :1], "dimension d >= 2"),
        (lambda p: p[None], r"shape \(N, d\)"),
        (lambda p: p[:8], "at least 9 rows"),
        (lambda p: [["a", "b", "c"]] * 20, "numeric"),
    ],
)
def test_bad_points_raise_value_error(cloud: np.ndarray, make: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        fusion.analyze(make(cloud))  # type: ignore[operator]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"scale": 0.0}, "scale must be a positive"),
        ({"scale": -1.0}, "scale must be a positive"),
        ({"scale": float("nan")}, "scale must be a positive"),
        ({"k": 0}, "k must be a positive integer"),
        ({"k": 2.5}, "k must be a positive integer"),
        ({"cutoff": 0}, "cutoff must be a positive"),
    ],
)
def test_bad_parameters_raise_value_error(cloud: np.ndarray, kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        fusion.analyze(cloud, **kwargs)  # type: ignore[arg-type]


def test_bad_covariances_raise_value_error(cloud: np.ndarray) -> None:
    good = np.broadcast_to(np.eye(3) * 1e-4, (50, 3, 3)).copy()
    with pytest.raises(ValueError, match=r"shape \(50, 3, 3\)"):
        fusion.analyze(cloud, covariances=good[:10])
    asym = good.copy()
    asym[3, 0, 1] = 1e-3
    with pytest.raises(ValueError, match="symmetric; 1 are not, first at index 3"):
        fusion.analyze(cloud, covariances=asym)
    neg = good.copy()
    neg[5] = -np.eye(3) * 1e-4
    with pytest.raises(ValueError, match=r"positive semi-definite.*index 5"):
        fusion.analyze(cloud, covariances=neg)
    nan = good.copy()
    nan[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        fusion.analyze(cloud, covariances=nan)


def test_bad_queries_and_grids_raise_value_error(cloud: np.ndarray) -> None:
    fits = fusion.analyze(cloud)
    with pytest.raises(ValueError, match="x has dimension 2"):
        fusion.likelihood_map(fits, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="x contains NaN"):
        fusion.confidence_map(fits, np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="lower < upper"):
        fusion.maps_on_grid(fits, lower=[0, 0, 0], upper=[1, 0, 1], resolution=4)
    with pytest.raises(ValueError, match="normal must not be the zero vector"):
        fusion.maps_on_plane(fits, origin=[0, 0, 0], normal=[0, 0, 0], extent=1.0, resolution=4)
    with pytest.raises(ValueError, match="resolution must be a positive integer"):
        fusion.maps_on_plane(fits, origin=[0, 0, 0], normal=[0, 0, 1], extent=1.0, resolution=0)
    with pytest.raises(ValueError, match="scales must contain"):
        fusion.scale_space(cloud, [])


def test_empty_query_gives_empty_maps(cloud: np.ndarray) -> None:
    fits = fusion.analyze(cloud)
    assert fusion.likelihood_map(fits, np.zeros((0, 3))).shape == (0,)
