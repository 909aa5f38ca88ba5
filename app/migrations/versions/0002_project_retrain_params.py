"""projects.retrain_params: defaults merged into every retraining job's params

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # server_default fills the existing rows; batch mode because SQLite cannot ALTER freely.
    with op.batch_alter_table("projects") as batch:
        batch.add_column(
            sa.Column("retrain_params", sa.JSON(), nullable=False, server_default=sa.text("'{}'"))
        )


def downgrade() -> None:
    with op.batch_alter_table("projects") as batch:
        batch.drop_column("retrain_params")
