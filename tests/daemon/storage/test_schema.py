"""Migrations, package data, URLs and the errors a user can meet opening a database."""

from __future__ import annotations

import importlib.resources
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text

from mocapbench.daemon.storage import Database, StorageError, normalise_url, safe_url
from mocapbench.daemon.storage.models import Base

REPO = Path(__file__).resolve().parents[3]
TABLES = {
    "station",
    "mocap_system",
    "subject",
    "session",
    "stage",
    "recording",
    "step",
    "score_set",
    "score_document",
    "score",
    "journal",
}


def test_migrated_schema_equals_the_models(db_url: str) -> None:
    db = Database.from_url(db_url)
    try:
        assert db.current_revision() is None
        db.upgrade()
        assert db.current_revision() == db.head_revision()
        tables = set(inspect(db.engine).get_table_names())
        assert tables == TABLES | {"alembic_version"}
        with db.engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True})
            assert compare_metadata(context, Base.metadata) == []
        db.upgrade()  # again: nothing to do, nothing broken
        status = db.status()
        assert status["up_to_date"] is True
        assert status["counts"] == dict.fromkeys(
            [t.__tablename__ for t in Base.__subclasses__()], 0
        )
        assert set(status["counts"]) == TABLES
    finally:
        db.close()


def test_the_migration_downgrades_to_empty_and_up_again(db_url: str) -> None:

    db = Database.from_url(db_url)
    try:
        db.upgrade()
        db.downgrade("base")
        assert set(inspect(db.engine).get_table_names()) <= {"alembic_version"}
        db.upgrade()
        assert set(inspect(db.engine).get_table_names()) == TABLES | {"alembic_version"}
    finally:
        db.close()


def test_migration_files_are_package_resources() -> None:
    migrations = importlib.resources.files("mocapbench.daemon.storage") / "migrations"
    assert (migrations / "env.py").is_file()
    assert (migrations / "script.py.mako").is_file()
    versions = [p.name for p in (migrations / "versions").iterdir() if p.name.endswith(".py")]
    assert any(name.startswith("0001_") for name in versions)


def test_the_build_ships_the_migrations(tmp_path: Path) -> None:
    """What a wheel (non-editable install) holds: setuptools' build_py from pyproject.toml,
    the step bdist_wheel runs, must collect env.py, the template and every version file."""
    pytest.importorskip("setuptools")
    shutil.copytree(
        REPO,
        tmp_path / "src",
        ignore=shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__"),
        symlinks=True,
    )
    result = subprocess.run(
        [sys.executable, "-c", "from setuptools import setup; setup()", "build_py", "-d", "out"],
        cwd=tmp_path / "src",
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    built = tmp_path / "src" / "out" / "mocapbench" / "daemon" / "storage" / "migrations"
    assert (built / "env.py").is_file() and (built / "script.py.mako").is_file()
    shipped = {p.name for p in (built / "versions").glob("*.py")}
    in_tree = {p.name for p in (REPO / "daemon/storage/migrations/versions").glob("*.py")}
    assert shipped == in_tree and any(name.startswith("0001_") for name in shipped)
    assert (built.parent / "py.typed").is_file()


def test_postgresql_urls_mean_psycopg_3() -> None:
    assert normalise_url("postgresql://u@h/db") == "postgresql+psycopg://u@h/db"
    assert normalise_url("postgres://u@h/db") == "postgresql+psycopg://u@h/db"
    assert normalise_url("postgresql+psycopg://u@h/db") == "postgresql+psycopg://u@h/db"
    assert normalise_url("sqlite:///x.db") == "sqlite:///x.db"
    assert safe_url("postgresql+psycopg://u:pw@h/db") == "postgresql+psycopg://u:***@h/db"


def test_sqlite_creates_the_parent_folder(tmp_path: Path) -> None:
    path = tmp_path / "a" / "b" / "station.db"
    with Database.from_url(f"sqlite:///{path}") as db:
        db.upgrade()
    assert path.is_file()


def test_in_memory_sqlite_keeps_one_database() -> None:
    with Database.from_url("sqlite://") as db:
        db.upgrade()
        assert db.ensure_subject("S01") == db.ensure_subject("S01")
        assert db.status()["counts"]["subject"] == 1


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("postgresql://mb:s3cret-pw@127.0.0.1:1/test", "connection refused"),
        ("postgresql://nobody_here:s3cret-pw@127.0.0.1:5432/test", "nobody_here"),
        ("mysql://mb:s3cret-pw@localhost/test", "only sqlite"),
        ("nonsense:s3cret-pw@where", "not a database URL"),
        ("postgresql+asyncpg://mb:s3cret-pw@localhost/test", "psycopg"),
    ],
)
def test_open_errors_are_one_line_without_the_password(url: str, expected: str) -> None:
    if "5432" in url:
        from storage_testing import require_postgres

        require_postgres()  # the server must answer to refuse the role
    with pytest.raises(StorageError) as raised:
        Database.from_url(url)
    message = str(raised.value)
    assert expected.lower() in message.lower()
    assert "s3cret-pw" not in message
    assert "\n" not in message


def test_an_unreadable_sqlite_path_is_a_storage_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(StorageError, match="cannot create"):
        Database.from_url(f"sqlite:///{blocker / 'sub' / 'x.db'}")
    not_a_db = tmp_path / "garbage.db"
    not_a_db.write_bytes(b"this is not a database file at all" * 100)
    with pytest.raises(StorageError, match="not a database"):
        Database.from_url(f"sqlite:///{not_a_db}")


def test_a_newer_database_is_refused(db: Database) -> None:
    with db.engine.begin() as connection:
        connection.execute(text("UPDATE alembic_version SET version_num = 'ffff_future'"))
    fresh = Database.from_url(db.engine.url.render_as_string(hide_password=False))
    try:
        status = fresh.status()
        assert status["current_revision"] == "ffff_future"
        assert status["newer_than_software"] is True and status["up_to_date"] is False
        with pytest.raises(StorageError, match="newer than this software"):
            fresh.upgrade()
        with pytest.raises(StorageError, match="newer than this software"):
            fresh.ensure_subject("S01")
    finally:
        fresh.close()


def test_an_empty_database_asks_for_an_upgrade(db_url: str) -> None:
    with Database.from_url(db_url) as db:
        with pytest.raises(StorageError, match="mocapbench db upgrade"):
            db.ensure_station("lab-1")
        assert db.status()["counts"] == {}


def test_the_revision_tool_finds_nothing_to_migrate(capsys: pytest.CaptureFixture[str]) -> None:
    from mocapbench.daemon.storage.revision import main, next_revision_id

    assert main(["--check"]) == 0
    assert "match the models" in capsys.readouterr().out
    versions = REPO / "daemon" / "storage" / "migrations" / "versions"
    newest = max(int(p.name[:4]) for p in versions.glob("[0-9]*_*.py"))
    assert next_revision_id() == f"{newest + 1:04d}"
