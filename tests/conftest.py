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
