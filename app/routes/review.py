"""The review queue over HTTP: most doubtful pseudo-labeled frames first, claimed with a
lease; decisions and their effect on the frame are :mod:`app.loop.review`'s.

Order: ``priority`` descending (see :mod:`app.loop.review` and ``docs/SERVICE.md``),
then item id ascending; the cursor is the last item's ``priority:id``. Items are listed
while undecided and not under another reviewer's live lease. After a decision the
retraining policy (:mod:`app.loop.retrain`) is checked, so the count trigger fires at once.
"""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, File, Path, Query, Request, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from sqlalchemy import and_, or_, select

from app.db.tables import FrameRow, LabelSetFrame, ReviewItem, utcnow
from app.deps import Annotator, ProjectId, SessionDep, SettingsDep, StoreDep
from app.enums import LIVE_REVIEW_ITEM, Decision, ReviewItemStatus
from app.loop import review
from app.loop.retrain import maybe_schedule_retrain
from app.problems import invalid, not_found
from app.responses import NPY, blob_response
from app.schemas import MAX_ID, ReviewItemOut, ReviewLinks, ReviewPage
from app.scoping import visible_project, visible_review_item

log = logging.getLogger("concord.api")
router = APIRouter(tags=["review"])

ItemId = Annotated[int, Path(ge=1, le=MAX_ID, description="Review item id")]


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


def _parse_cursor(cursor: str) -> tuple[float, int]:
    try:
        p, i = cursor.split(":", 1)
        return float(p), int(i)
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
    cursor: Annotated[str | None, Query(max_length=64)] = None,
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
        .where(ReviewItem.project_id == project_id, ReviewItem.status.in_(LIVE_REVIEW_ITEM))
        .where(
            or_(
                ReviewItem.status == ReviewItemStatus.OPEN,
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


def _full(request: Request, session: SessionDep, item: ReviewItem) -> ReviewItemOut:
    frame = session.get(FrameRow, item.frame_id)
    lsf = session.get(LabelSetFrame, item.label_set_frame_id)
    if frame is None or lsf is None:
        raise not_found("frame of review item", item.id)
    return _out(request, item, frame, lsf)


@router.get("/review-items/{item_id}", response_model=ReviewItemOut)
def get_item(
    item_id: ItemId, request: Request, session: SessionDep, principal: Annotator
) -> ReviewItemOut:
    return _full(request, session, visible_review_item(session, principal, item_id))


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
    item = visible_review_item(session, principal, item_id, lock=True)
    review.claim(session, item, principal.key_id, settings.review_lease_s)
    return _full(request, session, item)


@router.post("/review-items/{item_id}/release", response_model=ReviewItemOut)
def release(
    item_id: ItemId, request: Request, session: SessionDep, principal: Annotator
) -> ReviewItemOut:
    """Give the lease back (only its holder or an admin); releasing an open item is a no-op."""
    item = visible_review_item(session, principal, item_id, lock=True)
    review.release(session, item, principal.key_id, principal.is_admin)
    return _full(request, session, item)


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
    item = visible_review_item(session, principal, item_id, lock=True)
    review.decide(session, store, item, decision, principal.key_id, label, label_name)
    session.commit()
    _check_policy(request, item.project_id)
    return _full(request, session, item)


def _check_policy(request: Request, project_id: int) -> None:
    """Count trigger: start a retraining now if enough frames were accepted/corrected."""
    try:
        maybe_schedule_retrain(project_id, request.app.state.settings)
    except Exception as exc:  # the beat tick checks again; a decision never fails on this
        log.warning("retrain policy check failed: %s", exc)


@router.post("/review-items/{item_id}/accept", response_model=ReviewItemOut)
def accept(
    item_id: ItemId, request: Request, session: SessionDep, store: StoreDep, principal: Annotator
) -> ReviewItemOut:
    """The pseudo-label becomes the frame's human-verified label (the frame joins D^l)."""
    return _decide(request, session, store, principal, item_id, Decision.ACCEPT)


@router.post("/review-items/{item_id}/reject", response_model=ReviewItemOut)
def reject(
    item_id: ItemId, request: Request, session: SessionDep, store: StoreDep, principal: Annotator
) -> ReviewItemOut:
    """Exclude the frame from D^p; it stays in D^u."""
    return _decide(request, session, store, principal, item_id, Decision.REJECT)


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
        Decision.CORRECT,
        data,
        file.filename or "label",
    )


def _item_frame(
    session: SessionDep, principal: Annotator, item_id: int
) -> tuple[ReviewItem, FrameRow, LabelSetFrame]:
    item = visible_review_item(session, principal, item_id)
    frame = session.get(FrameRow, item.frame_id)
    lsf = session.get(LabelSetFrame, item.label_set_frame_id)
    if frame is None or lsf is None:
        raise not_found("frame of review item", item_id)
    return item, frame, lsf


@router.get("/review-items/{item_id}/scan", response_class=StreamingResponse)
def item_scan(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> StreamingResponse:
    """The frame's scan: ``.bin`` float32 (N, 4)."""
    _, frame, _ = _item_frame(session, principal, item_id)
    return blob_response(store, frame.scan_blob, f"{frame.name}.bin")


@router.get("/review-items/{item_id}/pseudo-labels", response_class=StreamingResponse)
def item_labels(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> StreamingResponse:
    """The pseudo-label: ``.label`` uint32 raw ids (0 = don't care, ``c < theta``)."""
    _, frame, lsf = _item_frame(session, principal, item_id)
    return blob_response(store, lsf.label_blob, f"{frame.name}.label")


@router.get("/review-items/{item_id}/confidence", response_class=StreamingResponse)
def item_confidence(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> StreamingResponse:
    """Per-point concordance confidence: ``.npy`` float32 (N,)."""
    _, frame, lsf = _item_frame(session, principal, item_id)
    return blob_response(store, lsf.confidence_blob, f"{frame.name}.npy", NPY)


@router.get("/review-items/{item_id}/votes", response_class=StreamingResponse)
def item_votes(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> StreamingResponse:
    """Agreement counts: ``.npy`` uint8 (N,), teachers whose argmax is the chosen label."""
    _, frame, lsf = _item_frame(session, principal, item_id)
    return blob_response(store, lsf.votes_blob, f"{frame.name}.npy", NPY)
