"""Administration (admin keys): API keys and the audit log."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, status
from sqlalchemy import select

from app.auth import KeyRequestError, create_key, revoke_key
from app.db.audit import record
from app.db.tables import ApiKey, AuditLog
from app.deps import Admin, SessionDep
from app.problems import Problem, not_found
from app.schemas import MAX_ID, AuditOut, KeyCreate, KeyCreated, KeyOut, Page

router = APIRouter(prefix="/admin", tags=["admin"])
KeyId = Annotated[int, Path(ge=1, le=MAX_ID, description="API key id")]


def key_out(k: ApiKey) -> KeyOut:
    return KeyOut(
        id=k.id,
        prefix=k.prefix,
        role=k.role,
        project_id=k.project_id,
        name=k.name,
        created_at=k.created_at,
        revoked_at=k.revoked_at,
    )


@router.post(
    "/keys",
    status_code=status.HTTP_201_CREATED,
    response_model=KeyCreated,
    summary="Create an API key (the secret is shown once)",
)
def create_api_key(body: KeyCreate, session: SessionDep, principal: Admin) -> KeyCreated:
    project_id = body.project_id
    if not principal.is_global:
        if project_id is None:
            project_id = principal.project_id
        if project_id != principal.project_id:
            raise Problem(
                403, "forbidden", "a project admin key may only create keys of its project"
            )
    try:
        row, key = create_key(session, body.role, project_id, body.name)
    except KeyRequestError as exc:
        raise Problem(
            422, "validation", str(exc), field="project_id" if "project" in str(exc) else "role"
        ) from None
    record(
        session,
        principal.key_id,
        "key.create",
        "api_key",
        row.id,
        role=row.role,
        project_id=project_id,
    )
    return KeyCreated(**key_out(row).model_dump(), key=key)


@router.get("/keys", response_model=list[KeyOut])
def list_keys(session: SessionDep, principal: Admin) -> list[KeyOut]:
    q = select(ApiKey).order_by(ApiKey.id)
    if not principal.is_global:
        q = q.where(ApiKey.project_id == principal.project_id)
    return [key_out(k) for k in session.scalars(q)]


@router.delete("/keys/{key_id}", response_model=KeyOut, summary="Revoke a key (idempotent)")
def revoke_api_key(key_id: KeyId, session: SessionDep, principal: Admin) -> KeyOut:
    row = session.get(ApiKey, key_id)
    if row is None or not (principal.is_global or row.project_id == principal.project_id):
        raise not_found("API key", key_id)
    revoke_key(session, key_id)
    record(session, principal.key_id, "key.revoke", "api_key", key_id)
    return key_out(row)


@router.get(
    "/audit", response_model=Page[AuditOut], summary="Audit log, newest first (global admin)"
)
def audit_log(
    session: SessionDep,
    principal: Admin,
    cursor: Annotated[
        int | None, Query(ge=1, le=MAX_ID, description="Entries older than this id")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> Page[AuditOut]:
    if not principal.is_global:
        raise Problem(403, "forbidden", "the audit log needs a global admin key")
    q = select(AuditLog)
    if cursor is not None:
        q = q.where(AuditLog.id < cursor)
    rows = list(session.scalars(q.order_by(AuditLog.id.desc()).limit(limit + 1)))
    more = len(rows) > limit
    rows = rows[:limit]
    items = [
        AuditOut(
            id=a.id,
            actor_key_id=a.actor_key_id,
            action=a.action,
            target_type=a.target_type,
            target_id=a.target_id,
            details=dict(a.details),
            at=a.at,
        )
        for a in rows
    ]
    return Page[AuditOut](items=items, next_cursor=rows[-1].id if more else None)
