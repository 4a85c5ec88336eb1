"""vendor takes and post-processed recordings

Stage rows name the vendor's own recording of the stage (``vendor_take``); recording rows say
where a recording comes from (``origin``: live, or post-processed for an imported export),
carry the post-processing actions of an imported file, and may be BVH or C3D.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14 10:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OLD_FORMATS = "format IN ('pcapng', 'mcf')"
NEW_FORMATS = "format IN ('pcapng', 'mcf', 'bvh', 'c3d')"


def upgrade() -> None:
    with op.batch_alter_table("stage", schema=None) as batch_op:
        batch_op.add_column(sa.Column("vendor_take", sa.String(length=120), nullable=True))
    with op.batch_alter_table("recording", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("origin", sa.String(length=32), nullable=False, server_default="live")
        )
        batch_op.add_column(sa.Column("post_processing", sa.JSON(), nullable=True))
        batch_op.drop_constraint(op.f("ck_recording_format"), type_="check")
        batch_op.create_check_constraint(op.f("ck_recording_format"), NEW_FORMATS)


def downgrade() -> None:
    op.execute("DELETE FROM recording WHERE format IN ('bvh', 'c3d')")
    with op.batch_alter_table("recording", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_recording_format"), type_="check")
        batch_op.create_check_constraint(op.f("ck_recording_format"), OLD_FORMATS)
        batch_op.drop_column("post_processing")
        batch_op.drop_column("origin")
    with op.batch_alter_table("stage", schema=None) as batch_op:
        batch_op.drop_column("vendor_take")
