"""score set identity of sweeps

A sweep's score set carries the hash of its parameters (``score_set.params_hash``); with the
session and the origin it is unique (a unique index), so a sweep started again, or a task that
a cluster runs twice after losing a worker, finds its set stored instead of adding a second
one. Sets of other origins keep NULL there (never compared by a unique index). An index, not a
table constraint, so that neither direction rebuilds the table on SQLite.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-21 15:05:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

INDEX = "ix_score_set_session_id_origin_params_hash"


def upgrade() -> None:
    with op.batch_alter_table("score_set", schema=None) as batch_op:
        batch_op.add_column(sa.Column("params_hash", sa.String(length=64), nullable=True))
    op.create_index(op.f(INDEX), "score_set", ["session_id", "origin", "params_hash"], unique=True)


def downgrade() -> None:
    op.drop_index(op.f(INDEX), table_name="score_set")
    # SQLite 3.35+ drops an unindexed column in place (no table rebuild under the score rows)
    op.drop_column("score_set", "params_hash")
