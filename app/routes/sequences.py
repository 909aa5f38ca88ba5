"""Sequences: upload an archive (or create an empty one for frame-by-frame upload), list, get."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.auth import Principal
from app.db.audit import record
from app.db.tables import FrameRow, SequenceRow
from app.deps import (
    Annotator,
    MetricsDep,
    ProjectId,
    SequenceId,
    SessionDep,
    SettingsDep,
    StoreDep,
)
from app.problems import Problem
from app.schemas import MAX_ID, Name, Page, SequenceCreate, SequenceOut
from app.scoping import project_class_map, visible_project, visible_sequence
from app.storage import BlobStore
from app.upload import (
    CONTENT_TYPES,
    IngestRequest,
    Limits,
    archive_kind,
    check_declared_length,
    check_idempotency_key,
    ingest_archive,
    receive_body,
    receive_form,
)
from models.classmap import ClassMap

router = APIRouter(tags=["sequences"])

_BINARY = {"schema": {"type": "string", "format": "binary"}}
UPLOAD_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": (
            "Either a .tar, .tar.gz or .zip of one SemanticKITTI sequence folder (velodyne/, "
            "optional labels/, poses.txt, calib.txt, optional times.txt) as the raw body "
            "(streamed to disk) or as form field `file` of a multipart form; or JSON "
            '`{"name": ...}` to create an empty sequence for frame-by-frame upload.'
        ),
        "content": {
            **{ct: _BINARY for ct in CONTENT_TYPES},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {"file": {"type": "string", "format": "binary"}},
                    "required": ["file"],
                }
            },
            "application/json": {"schema": SequenceCreate.model_json_schema()},
        },
    }
}


def labeled_counts(session: Session, ids: list[int]) -> dict[int, int]:
    if not ids:
        return {}
    rows = session.execute(
        select(FrameRow.sequence_id, func.count())
        .where(FrameRow.sequence_id.in_(ids), FrameRow.label_blob.is_not(None))
        .group_by(FrameRow.sequence_id)
    ).all()
    return {int(s): int(n) for s, n in rows}


def sequence_out(s: SequenceRow, labeled: int) -> SequenceOut:
    return SequenceOut(
        id=s.id,
        project_id=s.project_id,
        name=s.name,
        frame_count=s.frame_count,
        content_hash=s.content_hash,
        source=s.source,
        labeled_frames=labeled,
        created_at=s.created_at,
    )


@router.post(
    "/projects/{project_id}/sequences",
    status_code=status.HTTP_201_CREATED,
    response_model=SequenceOut,
    openapi_extra=UPLOAD_BODY,
    summary="Upload a sequence archive (or create an empty sequence)",
    responses={
        200: {
            "description": "A repeat of an earlier upload: the existing sequence",
            "model": SequenceOut,
        },
        409: {"description": "Idempotency-Key reused for different content"},
        413: {"description": "Body or unpacked archive over the size/ratio limits"},
        415: {"description": "Not a tar, tar.gz or zip"},
        422: {"description": "Invalid sequence; `member` names the file, `reason` says why"},
    },
)
async def upload_sequence(
    project_id: ProjectId,
    request: Request,
    response: Response,
    session: SessionDep,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    principal: Annotator,
    name: Annotated[
        Name | None, Query(description="Sequence name (default: its folder name)")
    ] = None,
    idempotency_key: Annotated[str | None, Header(alias="Idempotency-Key")] = None,
) -> SequenceOut:
    key = check_idempotency_key(idempotency_key)
    content_type = request.headers.get("content-type", "")
    if content_type.split(";")[0].strip().lower() == "application/json":
        body = await _read_json_body(request)
        return await run_in_threadpool(_create_empty, body, session, principal, project_id)
    # Database work runs in the threadpool, never on the event loop: on SQLite a blocked
    # BEGIN IMMEDIATE on the loop would stall the request that holds the lock.
    cmap = await run_in_threadpool(_project_class_map, session, principal, project_id)
    is_form = content_type.split(";")[0].strip().lower() == "multipart/form-data"
    declared = None if is_form else archive_kind(content_type)
    check_declared_length(request.headers.get("content-length"), settings.max_upload_bytes)
    limits = Limits(
        settings.max_upload_bytes,
        settings.max_expanded_bytes,
        settings.max_expansion_ratio,
        settings.max_archive_members,
    )
    try:
        with store.scratch_dir() as scratch:
            if is_form:
                received, declared = await receive_form(
                    request, scratch / "body", limits.max_upload_bytes
                )
            else:
                received = await receive_body(
                    request.stream(), scratch / "body", limits.max_upload_bytes
                )
            metrics.upload_bytes.labels("archive").inc(received.size)
            # Unpacking, validation and hashing are blocking: keep the event loop free.
            out, created = await run_in_threadpool(
                _ingest,
                session,
                store,
                IngestRequest(project_id, received, declared, limits, cmap, name, key),
                scratch,
                principal.key_id,
            )
    except Problem:
        metrics.uploads.labels("archive", "rejected").inc()
        raise
    metrics.uploads.labels("archive", "stored" if created else "duplicate").inc()
    if not created:
        response.status_code = status.HTTP_200_OK
    return out


def _ingest(
    session: Session, store: BlobStore, req: IngestRequest, scratch: Path, actor: int
) -> tuple[SequenceOut, bool]:
    stored = ingest_archive(session, store, req, scratch, actor)
    seq = stored.sequence
    out = sequence_out(seq, labeled_counts(session, [seq.id]).get(seq.id, 0))
    session.commit()
    return out, stored.created


def _project_class_map(session: Session, principal: Principal, project_id: int) -> ClassMap:
    """The project's class map (404 when not visible); commits, releasing SQLite's lock."""
    cmap = project_class_map(visible_project(session, principal, project_id))
    session.commit()
    return cmap


async def _read_json_body(request: Request) -> SequenceCreate:
    raw = await request.body()
    if len(raw) > 64 * 1024:
        raise Problem(413, "too-large", "JSON body over 64 KiB")
    try:
        return SequenceCreate.model_validate_json(raw)
    except ValidationError as exc:
        errors = [
            {"field": ".".join(str(x) for x in e["loc"]) or "body", "reason": e["msg"]}
            for e in exc.errors()
        ]
        detail = "; ".join(f"{e['field']}: {e['reason']}" for e in errors)
        raise Problem(422, "validation", detail, errors=errors) from None


def _create_empty(
    body: SequenceCreate, session: Session, principal: Principal, project_id: int
) -> SequenceOut:
    visible_project(session, principal, project_id)
    seq = SequenceRow(project_id=project_id, name=body.name, frame_count=0, source="frames")
    session.add(seq)
    session.flush()
    record(session, principal.key_id, "sequence.create", "sequence", seq.id, name=body.name)
    session.commit()
    return sequence_out(seq, 0)


@router.get("/projects/{project_id}/sequences", response_model=Page[SequenceOut])
def list_sequences(
    project_id: ProjectId,
    session: SessionDep,
    principal: Annotator,
    cursor: Annotated[int | None, Query(ge=0, le=MAX_ID)] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> Page[SequenceOut]:
    visible_project(session, principal, project_id)
    q = select(SequenceRow).where(SequenceRow.project_id == project_id)
    if cursor is not None:
        q = q.where(SequenceRow.id > cursor)
    rows = list(session.scalars(q.order_by(SequenceRow.id).limit(limit + 1)))
    more = len(rows) > limit
    rows = rows[:limit]
    counts = labeled_counts(session, [s.id for s in rows])
    return Page[SequenceOut](
        items=[sequence_out(s, counts.get(s.id, 0)) for s in rows],
        next_cursor=rows[-1].id if more else None,
    )


@router.get("/sequences/{sequence_id}", response_model=SequenceOut)
def get_sequence(sequence_id: SequenceId, session: SessionDep, principal: Annotator) -> SequenceOut:
    s = visible_sequence(session, principal, sequence_id)
    return sequence_out(s, labeled_counts(session, [s.id]).get(s.id, 0))
