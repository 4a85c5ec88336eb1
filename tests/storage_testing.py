"""Real databases for the storage tests: a SQLite file, or a fresh PostgreSQL database.

PostgreSQL is the server at 127.0.0.1:5432 (``MOCAPBENCH_TEST_POSTGRES`` names another): each
test gets a uniquely named database, dropped afterwards, so parallel runs never collide. Where
the server is unreachable the PostgreSQL half is skipped with the reason, except under CI
(``CI`` set), where .ci/run starts the server and a skip would hide a failure.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

POSTGRES_ADMIN_URL = os.environ.get(
    "MOCAPBENCH_TEST_POSTGRES", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
BACKENDS = ("sqlite", "postgresql")


def _admin_conninfo() -> tuple[str, str]:
    """(libpq conninfo of the admin database, URL prefix for a new database)."""
    from sqlalchemy.engine import make_url

    url = make_url(POSTGRES_ADMIN_URL)
    conninfo = " ".join(
        f"{key}={value}"
        for key, value in (
            ("host", url.host or "127.0.0.1"),
            ("port", url.port or 5432),
            ("user", url.username or "postgres"),
            ("password", url.password),
            ("dbname", url.database or "test"),
            ("connect_timeout", 5),
        )
        if value is not None
    )
    prefix = url.set(database="").render_as_string(hide_password=False).rstrip("/")
    return conninfo, prefix


def postgres_unreachable() -> str | None:
    """Why PostgreSQL cannot be used here, or None when it can."""
    try:
        import psycopg
    except ImportError:
        return "psycopg is not installed (pip install 'mocapbench[postgres]')"
    conninfo, _ = _admin_conninfo()
    try:
        with psycopg.connect(conninfo):
            return None
    except psycopg.OperationalError as exc:
        return f"PostgreSQL at {POSTGRES_ADMIN_URL} unreachable: {str(exc).strip().splitlines()[0]}"


def require_postgres() -> None:
    reason = postgres_unreachable()
    if reason is None:
        return
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI must run the PostgreSQL storage tests)")
    pytest.skip(reason)


@contextmanager
def fresh_postgres_database() -> Iterator[str]:
    """The URL of a new, empty PostgreSQL database; dropped (connections and all) on exit."""
    import psycopg

    require_postgres()
    conninfo, prefix = _admin_conninfo()
    name = f"mocapbench_test_{os.getpid()}_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(conninfo, autocommit=True) as admin:
        admin.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"{prefix}/{name}"
    finally:
        with psycopg.connect(conninfo, autocommit=True) as admin:
            admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@contextmanager
def database_url(backend: str, tmp_path: Path) -> Iterator[str]:
    """A URL of an empty database of ``backend`` ("sqlite" or "postgresql")."""
    if backend == "sqlite":
        # A nested folder that does not exist yet: Database creates it.
        yield f"sqlite:///{tmp_path / 'data' / 'station.db'}"
    elif backend == "postgresql":
        with fresh_postgres_database() as url:
            yield url
    else:
        raise ValueError(f"unknown backend {backend!r}")
