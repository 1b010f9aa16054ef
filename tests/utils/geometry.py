"""Random rotations and sampled curves for the numerical tests."""

from __future__ import annotations

import numpy as np


def random_rotation(rng: np.random.Generator, dim: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def circle(count: int, rng: np.random.Generator, radius: float = 1.0) -> np.ndarray:
    t = np.sort(rng.random(count)) * 2 * np.pi
    return radius * np.stack([np.cos(t), np.sin(t)], axis=1)
