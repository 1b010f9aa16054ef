"""The reliability suite (load, faults, hostile input): each check adds a row to a report.

Two sizes: reduced (the default, part of `make test`) and full (`make reliability`, i.e.
``SCANFUSE_RELIABILITY=full``), which also rewrites docs/RELIABILITY.md. The reduced run's table goes to
out/reliability/RELIABILITY.md, so that `make test` never changes a tracked file.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.utils.reliability import FULL, ROOT, Report


@pytest.fixture(scope="session")
def report() -> Iterator[Report]:
    collected = Report()
    yield collected
    if not collected.rows:
        return
    text = collected.markdown()
    out = ROOT / "out" / "reliability"
    out.mkdir(parents=True, exist_ok=True)
    (out / "RELIABILITY.md").write_text(text)
    if FULL:
        (ROOT / "docs" / "RELIABILITY.md").write_text(text)
