"""The station database (SQLAlchemy 2 + Alembic): SQLite by default, PostgreSQL by URL.

Importing this package imports SQLAlchemy; CLI commands import it inside the command.
"""

from .database import (
    Database,
    DatabaseUnreachable,
    MocapSystemInfo,
    ScoreRow,
    StepRow,
    StorageError,
    migrations_path,
    normalise_url,
    rows_from_score,
    safe_url,
)

__all__ = [
    "Database",
    "DatabaseUnreachable",
    "MocapSystemInfo",
    "ScoreRow",
    "StepRow",
    "StorageError",
    "migrations_path",
    "normalise_url",
    "rows_from_score",
    "safe_url",
]
