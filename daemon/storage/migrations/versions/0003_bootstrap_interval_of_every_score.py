"""bootstrap interval of every score

Score rows carry the measure's bootstrap interval over steps (``low``, ``high``; NULL where a
measure has none, and for every row scored before this revision).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-21 08:12:23
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("score", schema=None) as batch_op:
        batch_op.add_column(sa.Column("low", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("high", sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("score", schema=None) as batch_op:
        batch_op.drop_column("high")
        batch_op.drop_column("low")
