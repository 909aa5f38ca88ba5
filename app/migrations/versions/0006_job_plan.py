"""jobs.plan, job_chunks.plan: what a fanned-out job's chunks work from, written once

An evaluate job's models and an export job's manifest (``jobs.plan``) and their frames'
ground truth or archive entries (each chunk's ``job_chunks.plan``) are decided by the
parent task; its chunks (on any worker) and its finaliser read them back, so every chunk
works from the same decision even when models are promoted or frames reviewed meanwhile,
and a chunk reads its own frames' part of the plan only.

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
    with op.batch_alter_table("job_chunks") as batch:
        batch.add_column(sa.Column("plan", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("job_chunks") as batch:
        batch.drop_column("plan")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("plan")
