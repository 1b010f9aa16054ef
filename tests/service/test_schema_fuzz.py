"""schemathesis against the OpenAPI schema of a real server: whatever the input, never a 5xx."""

from __future__ import annotations

from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.utils.server import ALPHA

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis is a dev dependency (pip install -e '.[dev]')")
pytestmark = pytest.mark.timeout(900)


def test_no_generated_request_gives_a_server_error(server: str) -> None:
    from schemathesis.checks import not_a_server_error

    schema = schemathesis.openapi.from_url(f"{server}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10
    failures: list[str] = []
    calls = 0

    def exercise_for(operation: Any) -> Any:
        @given(data=st.data())
        @settings(max_examples=6, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def exercise(data: Any) -> None:
            nonlocal calls
            case = data.draw(operation.as_strategy())
            response = case.call(headers={"Authorization": f"Bearer {ALPHA}"}, timeout=60)
            calls += 1
            case.validate_response(response, checks=[not_a_server_error])

        return exercise

    for operation in operations:
        try:
            exercise_for(operation)()
        except Exception as exc:  # collect every operation's failure, then fail naming them all
            failures.append(f"{operation.method.upper()} {operation.path}: {exc}")
    assert not failures, "\n".join(failures)
    assert calls >= 3 * len(operations)
