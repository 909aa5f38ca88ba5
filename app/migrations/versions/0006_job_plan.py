"""jobs.plan: what every chunk of a fanned-out job works from, written once with its chunks

An evaluate job's model versions and an export job's frame entries and manifest are
decided by the parent task; its chunks (on any worker) and its finaliser read them back, so
every chunk works from the same decision even when models are promoted or frames reviewed
meanwhile.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("plan", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("plan")
