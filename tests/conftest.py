from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20041)


@pytest.fixture
def shared_data() -> Path:
    """../shared/data beside the checkout; tests that need it are skipped with the reason when absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not present at {SHARED_DATA} (only in checkouts with ../shared beside them)")
    return SHARED_DATA


def random_rotation(rng: np.random.Generator, dim: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def circle(count: int, rng: np.random.Generator, radius: float = 1.0) -> np.ndarray:
    t = np.sort(rng.random(count)) * 2 * np.pi
    return radius * np.stack([np.cos(t), np.sin(t)], axis=1)
