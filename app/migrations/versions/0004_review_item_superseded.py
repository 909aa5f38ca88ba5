"""review items: a ``superseded`` status, and at most one live (open or claimed) item per frame

A frame pseudo-labeled again closes its older label set's undecided item as superseded
(:func:`app.loop.review.upsert_review_item`); the partial unique index makes a second live
item of one frame impossible on both databases.

Revision ID: 0004
Revises: 0002
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0002"
branch_labels = None
depends_on = None

OLD = ("open", "claimed", "decided")
NEW = (*OLD, "superseded")
LIVE = "status IN ('open', 'claimed')"


def upgrade() -> None:
    with op.batch_alter_table("review_items") as batch:
        batch.drop_constraint(op.f("ck_review_items_review_item_status"), type_="check")
        batch.create_check_constraint("review_item_status", sa.column("status").in_(NEW))
    # Earlier versions could leave two live items of one frame: keep the newest live one.
    op.execute(
        f"UPDATE review_items SET status = 'superseded', claimed_by = NULL, "
        f"lease_expires_at = NULL WHERE {LIVE} AND id NOT IN (SELECT max(id) FROM "
        f"review_items WHERE {LIVE} GROUP BY frame_id)"
    )
    with op.batch_alter_table("review_items") as batch:
        batch.create_index(
            "uq_review_items_live_frame",
            ["frame_id"],
            unique=True,
            postgresql_where=sa.text(LIVE),
            sqlite_where=sa.text(LIVE),
        )


def downgrade() -> None:
    with op.batch_alter_table("review_items") as batch:
        batch.drop_index("uq_review_items_live_frame")
    op.execute("DELETE FROM review_items WHERE status = 'superseded'")
    with op.batch_alter_table("review_items") as batch:
        batch.drop_constraint(op.f("ck_review_items_review_item_status"), type_="check")
        batch.create_check_constraint("review_item_status", sa.column("status").in_(OLD))
