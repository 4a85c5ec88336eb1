"""schemathesis over the API's own OpenAPI schema, against the daemon served by a real uvicorn
on loopback: generated requests (valid and invalid, with the bearer token) never get a 5xx.

Bounded: a few dozen examples per operation (SCHEMA_EXAMPLES overrides it for a longer hunt).
Left out: ``GET /events/stream`` (an endless stream; the end-to-end tests read it). The session
actions stay in: the generated requests carry the token but never the control lease, so none
of them can start a session, let alone a belt. The rate limit of wrong tokens is set out of
reach, so every request reaches its endpoint.
"""

from __future__ import annotations

import os
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, given, settings
from live_api_testing import AUTH, live_api
from schemathesis.checks import not_a_server_error

from mocapbench.daemon.settings import ApiSettings

SKIPPED = {"/api/v1/events/stream"}
EXAMPLES = int(os.environ.get("SCHEMA_EXAMPLES", "40"))


def test_no_request_gets_a_server_error(tmp_path: Path) -> None:
    with live_api(tmp_path, ApiSettings(token_failures=10**6)) as api:
        schema = schemathesis.openapi.from_url(f"{api.url}/api/v1/openapi.json")
        tested = []
        for result in schema.get_all_operations():
            operation = result.ok()
            if operation.path in SKIPPED:
                continue
            tested.append(f"{operation.method.upper()} {operation.path}")

            @given(case=operation.as_strategy())
            @settings(
                max_examples=EXAMPLES,
                deadline=None,
                database=None,
                suppress_health_check=list(HealthCheck),
            )
            def no_server_error(case: schemathesis.Case) -> None:
                case.call_and_validate(
                    base_url=api.url, headers=AUTH, checks=[not_a_server_error], timeout=30
                )

            no_server_error()
    assert len(tested) >= 19, tested  # every operation of the schema but the stream
