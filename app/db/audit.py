"""Audit log writes: who (API key id) did what to which object."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from app.db.tables import AuditLog


def record(
    session: Session,
    actor_key_id: int | None,
    action: str,
    target_type: str,
    target_id: object | None = None,
    **details: Any,
) -> AuditLog:
    """Add an audit row in the caller's transaction (it commits or rolls back with it)."""
    row = AuditLog(
        actor_key_id=actor_key_id,
        action=action,
        target_type=target_type,
        target_id=None if target_id is None else str(target_id),
        details=details,
    )
    session.add(row)
    return row
