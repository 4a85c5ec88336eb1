"""score document of every set

Each score set keeps the scorer's whole result document (curves, step durations, resampled
values) in ``score_document``, so reports and comparisons render from the store; sets scored
before this revision have none and are scored again from their recording when reported.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-21 12:30:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "score_document",
        sa.Column("score_set_id", sa.Integer(), nullable=False),
        sa.Column("document", sa.JSON(), nullable=False),
        sa.Column("bytes", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(
            ["score_set_id"],
            ["score_set.id"],
            name=op.f("fk_score_document_score_set_id_score_set"),
        ),
        sa.PrimaryKeyConstraint("score_set_id", name=op.f("pk_score_document")),
    )


def downgrade() -> None:
    op.drop_table("score_document")
