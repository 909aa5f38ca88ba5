"""The review queue: most doubtful pseudo-labeled frames first, claimed with a lease.

Order: ``priority`` descending (see :mod:`app.review_priority` and ``docs/SERVICE.md``),
then item id ascending; the cursor is the last item's ``priority:id``. Items are listed
while undecided and not under another reviewer's live lease.

Decisions (idempotent: repeating the same decision returns the same result, a different
one is a 409):

* ``accept``: the pseudo-label becomes the frame's human-verified label; the frame joins
  ``D^l`` (split ``labeled``).
* ``reject``: the frame leaves ``D^p`` and stays in ``D^u`` (split ``unlabeled``).
* ``correct``: an uploaded ``.label`` (uint32 raw ids, one per point) becomes the frame's
  label in ``D^l``.

Every claim, release and decision is written to the audit log. After a decision the
retraining policy is checked, so the count trigger fires at once.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, File, Path, Query, Request, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response
from pydantic import BaseModel
from sqlalchemy import and_, or_, select

from app.db.audit import record
from app.db.tables import FrameRow, LabelSetFrame, Project, ReviewItem, utcnow
from app.deps import (
    MAX_ID,
    Annotator,
    ProjectId,
    SessionDep,
    SettingsDep,
    StoreDep,
    visible_project,
)
from app.problems import Problem, conflict, invalid, not_found
from models.classmap import ClassMap
from models.errors import DataError

router = APIRouter(tags=["review"])

ItemId = Annotated[int, Path(ge=1, le=MAX_ID, description="Review item id")]
Decision = Literal["accept", "reject", "correct"]
NEW_STATUS = {"accept": "accepted", "reject": "rejected", "correct": "corrected"}


class ReviewLinks(BaseModel):
    scan: str
    pseudo_labels: str
    confidence: str
    votes: str


class ReviewItemOut(BaseModel):
    id: int
    project_id: int
    frame_id: int
    sequence_id: int
    frame_index: int
    frame_name: str
    label_set_id: int
    priority: float
    stats: dict[str, Any]
    status: str
    claimed_by: int | None
    lease_expires_at: dt.datetime | None
    decision: str | None
    decided_by: int | None
    decided_at: dt.datetime | None
    links: ReviewLinks


class ReviewPage(BaseModel):
    items: list[ReviewItemOut]
    next_cursor: str | None = None


def _out(request: Request, item: ReviewItem, frame: FrameRow, lsf: LabelSetFrame) -> ReviewItemOut:
    base = f"/api/v1/review-items/{item.id}"
    return ReviewItemOut(
        id=item.id,
        project_id=item.project_id,
        frame_id=item.frame_id,
        sequence_id=frame.sequence_id,
        frame_index=frame.index,
        frame_name=frame.name,
        label_set_id=lsf.label_set_id,
        priority=item.priority,
        stats=dict(item.stats or {}),
        status=item.status,
        claimed_by=item.claimed_by,
        lease_expires_at=item.lease_expires_at,
        decision=item.decision,
        decided_by=item.decided_by,
        decided_at=item.decided_at,
        links=ReviewLinks(
            scan=f"{base}/scan",
            pseudo_labels=f"{base}/pseudo-labels",
            confidence=f"{base}/confidence",
            votes=f"{base}/votes",
        ),
    )


# A float as repr() writes it, then the item id (a PostgreSQL INTEGER: at most 10 digits).
CURSOR_PATTERN = r"^-?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][-+]?[0-9]+)?:[0-9]{1,10}$"


def _parse_cursor(cursor: str) -> tuple[float, int]:
    try:
        p, i = cursor.split(":", 1)
        # No id passes MAX_ID; comparing with a larger one would be a database error.
        return float(p), min(int(i), MAX_ID)
    except ValueError:
        raise invalid(
            "cursor: expected the next_cursor of a previous page", field="cursor"
        ) from None


@router.get("/projects/{project_id}/review-queue", response_model=ReviewPage)
def review_queue(
    project_id: ProjectId,
    request: Request,
    session: SessionDep,
    principal: Annotator,
    cursor: Annotated[
        str | None,
        Query(
            max_length=64,
            pattern=CURSOR_PATTERN,
            description="The next_cursor of the previous page ('priority:id')",
        ),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
) -> ReviewPage:
    """Undecided pseudo-labeled frames, highest priority first (cursor pagination).

    ``priority = (w_conf (1 - mean confidence) + w_dis disagreement + w_rare rare-class share
    + w_cov (1 - coverage at theta)) / sum(w)``; all weights 1 unless the project's
    ``review_settings`` override them. Items under another reviewer's live lease are hidden.
    """
    visible_project(session, principal, project_id)
    now = utcnow()
    q = (
        select(ReviewItem, FrameRow, LabelSetFrame)
        .join(FrameRow, ReviewItem.frame_id == FrameRow.id)
        .join(LabelSetFrame, ReviewItem.label_set_frame_id == LabelSetFrame.id)
        .where(ReviewItem.project_id == project_id, ReviewItem.status != "decided")
        .where(
            or_(
                ReviewItem.status == "open",
                ReviewItem.lease_expires_at < now,
                ReviewItem.claimed_by == principal.key_id,
            )
        )
    )
    if cursor:
        p, i = _parse_cursor(cursor)
        q = q.where(or_(ReviewItem.priority < p, and_(ReviewItem.priority == p, ReviewItem.id > i)))
    rows = session.execute(
        q.order_by(ReviewItem.priority.desc(), ReviewItem.id.asc()).limit(limit + 1)
    ).all()
    items = [_out(request, it, fr, lsf) for it, fr, lsf in rows[:limit]]
    nxt = None
    if len(rows) > limit:
        last = rows[limit - 1][0]
        nxt = f"{last.priority!r}:{last.id}"
    return ReviewPage(items=items, next_cursor=nxt)


def _item(
    session: SessionDep, principal: Annotator, item_id: int, lock: bool = False
) -> ReviewItem:
    item = session.get(ReviewItem, item_id, with_for_update=lock)
    if item is None or not principal.can_see(item.project_id):
        raise not_found("review item", item_id)
    return item


def _full(request: Request, session: SessionDep, item: ReviewItem) -> ReviewItemOut:
    frame = session.get(FrameRow, item.frame_id)
    lsf = session.get(LabelSetFrame, item.label_set_frame_id)
    assert frame is not None and lsf is not None
    return _out(request, item, frame, lsf)


def _held_by_other(item: ReviewItem, key_id: int, now: dt.datetime) -> bool:
    return (
        item.status == "claimed"
        and item.claimed_by is not None
        and item.claimed_by != key_id
        and item.lease_expires_at is not None
        and item.lease_expires_at > now
    )


@router.get("/review-items/{item_id}", response_model=ReviewItemOut)
def get_item(
    item_id: ItemId, request: Request, session: SessionDep, principal: Annotator
) -> ReviewItemOut:
    return _full(request, session, _item(session, principal, item_id))


@router.post("/review-items/{item_id}/claim", response_model=ReviewItemOut)
def claim(
    item_id: ItemId,
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    principal: Annotator,
) -> ReviewItemOut:
    """Take a lease of ``CONCORD_REVIEW_LEASE_S`` seconds (re-claiming extends it).

    409 while another reviewer's lease is live, or when the item is already decided.
    """
    item = _item(session, principal, item_id, lock=True)
    now = utcnow()
    if item.status == "decided":
        raise conflict(f"review item {item_id} is already decided", decision=item.decision)
    if _held_by_other(item, principal.key_id, now):
        raise conflict(
            f"review item {item_id} is claimed by another reviewer",
            lease_expires_at=item.lease_expires_at.isoformat() if item.lease_expires_at else None,
        )
    item.status = "claimed"
    item.claimed_by = principal.key_id
    item.lease_expires_at = now + dt.timedelta(seconds=settings.review_lease_s)
    record(session, principal.key_id, "review.claim", "review_item", item.id)
    session.flush()
    return _full(request, session, item)


@router.post("/review-items/{item_id}/release", response_model=ReviewItemOut)
def release(
    item_id: ItemId, request: Request, session: SessionDep, principal: Annotator
) -> ReviewItemOut:
    """Give the lease back (only its holder or an admin); releasing an open item is a no-op."""
    item = _item(session, principal, item_id, lock=True)
    if item.status == "claimed":
        if item.claimed_by != principal.key_id and not principal.is_admin:
            raise conflict(f"review item {item_id} is claimed by another reviewer")
        item.status = "open"
        item.claimed_by = None
        item.lease_expires_at = None
        record(session, principal.key_id, "review.release", "review_item", item.id)
    session.flush()
    return _full(request, session, item)


def _validate_label(data: bytes, frame: FrameRow, cmap: ClassMap, name: str) -> np.ndarray:
    if len(data) % 4:
        raise Problem(
            422,
            "label-size",
            f"{name}: {len(data)} bytes is not a multiple of 4 (uint32 labels)",
            member=name,
        )
    raw = np.frombuffer(data, dtype="<u4")
    if len(raw) != frame.point_count:
        raise Problem(
            422,
            "label-count",
            f"{name}: {len(raw)} labels for {frame.point_count} points",
            member=name,
        )
    try:
        cmap.to_train(raw.astype(np.uint32), name)
    except DataError as exc:
        raise Problem(422, exc.code, str(exc), member=name) from None
    return raw


def _decide(
    request: Request,
    session: SessionDep,
    store: StoreDep,
    principal: Annotator,
    item_id: int,
    decision: Decision,
    label: bytes | None = None,
    label_name: str = "label",
) -> ReviewItemOut:
    item = _item(session, principal, item_id, lock=True)
    now = utcnow()
    if item.status == "decided":
        if item.decision == decision and (decision != "correct" or _same_label(item, label)):
            return _full(request, session, item)  # idempotent repeat
        raise conflict(
            f"review item {item_id} already decided: {item.decision}", decision=item.decision
        )
    if _held_by_other(item, principal.key_id, now):
        raise conflict(f"review item {item_id} is claimed by another reviewer")
    frame = session.get(FrameRow, item.frame_id, with_for_update=True)
    lsf = session.get(LabelSetFrame, item.label_set_frame_id)
    if frame is None or lsf is None:
        raise not_found("frame of review item", item_id)
    if decision == "correct":
        assert label is not None
        project = session.get(Project, item.project_id)
        assert project is not None
        cmap = ClassMap.from_yaml_text(project.class_map_yaml, name=project.class_map_name)
        raw = _validate_label(label, frame, cmap, label_name)
        blob = store.put_bytes(raw.astype("<u4").tobytes())
        item.corrected_label_blob = blob
        frame.label_blob, frame.split = blob, "labeled"
    elif decision == "accept":
        frame.label_blob, frame.split = lsf.label_blob, "labeled"
    frame.review_status = NEW_STATUS[decision]
    item.status, item.decision = "decided", decision
    item.decided_by, item.decided_at = principal.key_id, now
    item.lease_expires_at = None
    record(
        session,
        principal.key_id,
        f"review.{decision}",
        "review_item",
        item.id,
        frame_id=frame.id,
        label_set_frame_id=lsf.id,
    )
    session.commit()
    _check_policy(request, item.project_id)
    return _full(request, session, item)


def _same_label(item: ReviewItem, label: bytes | None) -> bool:
    import hashlib

    return label is not None and hashlib.sha256(label).hexdigest() == item.corrected_label_blob


def _check_policy(request: Request, project_id: int) -> None:
    """Count trigger: start a retraining now if enough frames were accepted/corrected."""
    import logging

    from worker.schedule import maybe_schedule_retrain

    try:
        maybe_schedule_retrain(project_id, request.app.state.settings)
    except Exception as exc:  # the beat tick checks again; a decision never fails on this
        logging.getLogger("concord.api").warning("retrain policy check failed: %s", exc)


@router.post("/review-items/{item_id}/accept", response_model=ReviewItemOut)
def accept(
    item_id: ItemId, request: Request, session: SessionDep, store: StoreDep, principal: Annotator
) -> ReviewItemOut:
    """The pseudo-label becomes the frame's human-verified label (the frame joins D^l)."""
    return _decide(request, session, store, principal, item_id, "accept")


@router.post("/review-items/{item_id}/reject", response_model=ReviewItemOut)
def reject(
    item_id: ItemId, request: Request, session: SessionDep, store: StoreDep, principal: Annotator
) -> ReviewItemOut:
    """Exclude the frame from D^p; it stays in D^u."""
    return _decide(request, session, store, principal, item_id, "reject")


@router.post("/review-items/{item_id}/correct", response_model=ReviewItemOut)
async def correct(
    item_id: ItemId,
    request: Request,
    session: SessionDep,
    store: StoreDep,
    principal: Annotator,
    file: Annotated[UploadFile, File(description="corrected .label: uint32 raw ids per point")],
) -> ReviewItemOut:
    """Upload a corrected ``.label``; it becomes the frame's label in D^l."""
    data = await file.read()
    # the decision does blocking database work: keep it off the event loop (SQLite writers
    # wait on a busy lock, which would stall every other request)
    return await run_in_threadpool(
        _decide,
        request,
        session,
        store,
        principal,
        item_id,
        "correct",
        data,
        file.filename or "label",
    )


def _blob_response(store: StoreDep, blob: str | None, media: str, filename: str) -> Response:
    if blob is None:
        raise not_found("blob", filename)
    headers = {"Content-Disposition": f'attachment; filename="{filename}"'}
    return Response(store.get_bytes(blob), media_type=media, headers=headers)


@router.get("/review-items/{item_id}/scan", response_class=Response)
def item_scan(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> Response:
    """The frame's scan: ``.bin`` float32 (N, 4)."""
    item = _item(session, principal, item_id)
    frame = session.get(FrameRow, item.frame_id)
    assert frame is not None
    return _blob_response(store, frame.scan_blob, "application/octet-stream", f"{frame.name}.bin")


def _lsf(session: SessionDep, principal: Annotator, item_id: int) -> tuple[LabelSetFrame, str]:
    item = _item(session, principal, item_id)
    lsf = session.get(LabelSetFrame, item.label_set_frame_id)
    frame = session.get(FrameRow, item.frame_id)
    assert lsf is not None and frame is not None
    return lsf, frame.name


@router.get("/review-items/{item_id}/pseudo-labels", response_class=Response)
def item_labels(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> Response:
    """The pseudo-label: ``.label`` uint32 raw ids (0 = don't care, ``c < theta``)."""
    lsf, name = _lsf(session, principal, item_id)
    return _blob_response(store, lsf.label_blob, "application/octet-stream", f"{name}.label")


@router.get("/review-items/{item_id}/confidence", response_class=Response)
def item_confidence(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> Response:
    """Per-point concordance confidence: ``.npy`` float32 (N,)."""
    lsf, name = _lsf(session, principal, item_id)
    return _blob_response(store, lsf.confidence_blob, "application/octet-stream", f"{name}.npy")


@router.get("/review-items/{item_id}/votes", response_class=Response)
def item_votes(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> Response:
    """Agreement counts: ``.npy`` uint8 (N,), teachers whose argmax is the chosen label."""
    lsf, name = _lsf(session, principal, item_id)
    return _blob_response(store, lsf.votes_blob, "application/octet-stream", f"{name}.npy")
