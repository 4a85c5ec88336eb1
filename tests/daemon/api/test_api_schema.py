"""schemathesis over the API's own OpenAPI schema: generated requests (valid and invalid, with
the bearer token) never get a 5xx.

Bounded: a few examples per operation. Left out: ``GET /events/stream`` (an endless stream; the
end-to-end tests read it). The session actions stay in: the generated requests carry the token
but never the control lease, so none of them can start a session, let alone a belt.
"""

from __future__ import annotations

from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error

from mocapbench.daemon.api import Daemon, create_app
from mocapbench.daemon.storage import Database

from .test_api_app import AUTH, TOKEN, station_settings

SKIPPED = {"/api/v1/events/stream"}
EXAMPLES = 12


def test_no_request_gets_a_server_error(tmp_path: Path) -> None:
    settings_ = station_settings(tmp_path)
    db = Database.from_url(settings_.storage.url)
    db.upgrade()
    app = create_app(Daemon(settings_, db, token=TOKEN), manage=False)
    schema = schemathesis.openapi.from_asgi("/api/v1/openapi.json", app)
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
            case.call_and_validate(headers=AUTH, checks=[not_a_server_error])

        no_server_error()
    db.close()
    assert len(tested) >= 19, tested  # every operation of the schema but the stream
