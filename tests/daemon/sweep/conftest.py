"""The sweep tests' recorded sessions (written once per run) and databases of both kinds."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from storage_testing import BACKENDS, database_url
from sweep_testing import Recorded, write_recordings


@pytest.fixture(scope="session")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> list[Recorded]:
    return write_recordings(tmp_path_factory.mktemp("sweep-recordings"))


@pytest.fixture(params=BACKENDS)
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """The URL of an empty database (not migrated), SQLite and PostgreSQL."""
    with database_url(request.param, tmp_path) as url:
        yield url
