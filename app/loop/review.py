"""Review: which pseudo-labeled frames a human should look at first, and what a decision
does to a frame.

Priority. Per frame we compute four statistics from its pseudo-label arrays, each in
``[0, 1]``:

* ``mean_confidence``: mean concordance confidence ``c`` over the frame's points;
* ``disagreement``: :func:`models.concordance.teacher_disagreement`, the mean share of
  the *other* teachers that did not vote for ``k*`` (0 when ``T == 1``);
* ``rare_fraction``: fraction of points whose predicted class is rare in ``D^l``
  (labeled frequency below ``rare_freq``, or absent);
* ``coverage``: fraction of points with ``c >= theta`` (the rest become don't-care).

The priority (higher = review first) is a weighted sum, documented in ``docs/SERVICE.md``::

    priority = w_conf * (1 - mean_confidence) + w_dis * disagreement
             + w_rare * rare_fraction + w_cov * (1 - coverage)

normalised by the sum of the weights so it stays in ``[0, 1]``.

Decisions (idempotent: repeating the same decision returns the same result, a different
one is a :class:`~app.loop.errors.ConflictError`):

* ``accept``: the pseudo-label becomes the frame's human-verified label; the frame joins
  ``D^l`` (split ``labeled``).
* ``reject``: the frame leaves ``D^p`` and stays in ``D^u`` (split ``unlabeled``).
* ``correct``: an uploaded ``.label`` (uint32 raw ids, one per point) becomes the frame's
  label in ``D^l``.

Claims are leases: an item claimed by another reviewer whose lease is live cannot be
claimed or decided. Every claim, release and decision is written to the audit log.

One live item per frame: pseudo-labeling a frame again supersedes its undecided item of the
older label set (``superseded``; claiming or deciding it is a 409 naming the new item).
"""

from __future__ import annotations

import datetime as dt
import hashlib
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import (
    JSON,
    DateTime,
    Integer,
    Select,
    String,
    bindparam,
    cast,
    insert,
    literal_column,
    or_,
    select,
    update,
)
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.sql.dml import Update

from app.db.audit import record
from app.db.session import first_precompiled
from app.db.tables import AuditLog, FrameRow, LabelSetFrame, Project, ReviewItem, utcnow
from app.enums import LIVE_REVIEW_ITEM, Decision, ReviewItemStatus, ReviewStatus, Split
from app.loop.errors import ConflictError, InvalidError, NotFoundError
from app.storage import BlobStore
from models.classmap import ClassMap
from models.concordance import teacher_disagreement
from models.errors import DataError


@dataclass(frozen=True)
class PriorityWeights:
    """Weights of the four statistics (a project's ``review_settings`` may set them)."""

    confidence: float = 1.0
    disagreement: float = 1.0
    rare: float = 1.0
    coverage: float = 1.0

    def total(self) -> float:
        t = self.confidence + self.disagreement + self.rare + self.coverage
        if t <= 0:
            raise ValueError("review priority weights must sum to a positive number")
        return t


@dataclass(frozen=True)
class FrameStats:
    mean_confidence: float
    disagreement: float
    rare_fraction: float
    coverage: float
    points: int

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def class_frequencies(counts: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Per-class point counts ``(K,)`` in ``D^l`` -> frequencies ``(K,) float64``.

    Sums to 1; all zeros when ``D^l`` is empty.
    """
    c = np.asarray(counts, dtype=np.float64).reshape(-1)
    total = c.sum()
    return c / total if total > 0 else np.zeros_like(c)


def review_stats(
    label: npt.ArrayLike,
    confidence: npt.ArrayLike,
    votes: npt.ArrayLike,
    n_teachers: int,
    theta: float,
    class_freq: npt.ArrayLike,
    rare_freq: float = 0.01,
) -> FrameStats:
    """Statistics of one pseudo-labeled frame.

    ``label``: (P,) int training ids ``k*`` (before the ``theta`` ignore), ``confidence``:
    (P,) float32 ``c``, ``votes``: (P,) int number of teachers agreeing with ``k*``
    (including the strongest one, so ``1..T``), ``class_freq``: (K,) float labeled-set
    frequency per training id. Empty frames get confidence 1 and no disagreement.
    """
    lab = np.asarray(label).reshape(-1).astype(np.int64)
    conf = np.asarray(confidence, dtype=np.float64).reshape(-1)
    v = np.asarray(votes).reshape(-1).astype(np.float64)
    freq = np.asarray(class_freq, dtype=np.float64).reshape(-1)
    if not (len(lab) == len(conf) == len(v)):
        raise ValueError(
            f"label/confidence/votes lengths differ: {len(lab)}, {len(conf)}, {len(v)}"
        )
    p = len(lab)
    if p == 0:
        return FrameStats(1.0, 0.0, 0.0, 1.0, 0)
    dis = teacher_disagreement(v, n_teachers)
    # A class id outside the map's range counts as rare (never seen in D^l).
    in_range = (lab >= 0) & (lab < len(freq))
    f = np.where(in_range, freq[np.clip(lab, 0, len(freq) - 1)], 0.0) if len(freq) else np.zeros(p)
    rare = float(np.mean(f < rare_freq))
    return FrameStats(
        mean_confidence=float(conf.mean()),
        disagreement=dis,
        rare_fraction=rare,
        # Compare in float32, as the concordance threshold does, so c == theta counts.
        coverage=float(np.mean(conf.astype(np.float32) >= np.float32(theta))),
        points=p,
    )


def priority(
    mean_confidence: npt.ArrayLike,
    disagreement: npt.ArrayLike,
    rare_fraction: npt.ArrayLike,
    coverage: npt.ArrayLike,
    weights: PriorityWeights | None = None,
) -> npt.NDArray[np.float64]:
    """Priority ``(F,) float64`` in ``[0, 1]`` for ``F`` frames (higher = review first)."""
    w = weights or PriorityWeights()
    mc = np.asarray(mean_confidence, dtype=np.float64)
    score = (
        w.confidence * (1.0 - mc)
        + w.disagreement * np.asarray(disagreement, dtype=np.float64)
        + w.rare * np.asarray(rare_fraction, dtype=np.float64)
        + w.coverage * (1.0 - np.asarray(coverage, dtype=np.float64))
    )
    return np.clip(score / w.total(), 0.0, 1.0)


def frame_priority(stats: FrameStats, weights: PriorityWeights | None = None) -> float:
    """Priority of one frame from its :class:`FrameStats`."""
    return float(
        priority(
            [stats.mean_confidence],
            [stats.disagreement],
            [stats.rare_fraction],
            [stats.coverage],
            weights,
        )[0]
    )


def project_weights(review_settings: dict[str, Any]) -> PriorityWeights:
    """The priority weights a project's ``review_settings`` set (1 for the others)."""
    names = ("confidence", "disagreement", "rare", "coverage")
    return PriorityWeights(**{k: float(review_settings[k]) for k in names if k in review_settings})


def upsert_review_item(
    db: Session,
    project_id: int,
    frame_id: int,
    label_set_frame_id: int,
    stats: FrameStats,
    weights: PriorityWeights,
    n_teachers: int,
) -> ReviewItem | None:
    """The frame's live review item for this label set frame, with its priority; ``None``
    when a reviewer moved the frame out of ``D^u`` meanwhile (nothing left to review).

    A newer pseudo-label supersedes the frame's undecided items of older label sets (open,
    or claimed: their reviewer's decision then gets a 409 ``superseded``), so a frame has
    at most one live item; the partial unique index ``uq_review_items_live_frame`` holds it.
    The items are locked before the frame, as a decision locks them, and a concurrent
    upsert of the same frame (two label sets at once) that wins the index makes this one
    supersede it in turn. The frame becomes ``pending``. Does not commit.
    """
    for _ in range(3):
        try:
            with db.begin_nested():
                return _upsert_live_item(
                    db, project_id, frame_id, label_set_frame_id, stats, weights, n_teachers
                )
        except IntegrityError:  # another label set's item of the frame went live first
            continue
    raise ConflictError(f"frame {frame_id}: review item kept changing", frame_id=frame_id)


def _upsert_live_item(
    db: Session,
    project_id: int,
    frame_id: int,
    label_set_frame_id: int,
    stats: FrameStats,
    weights: PriorityWeights,
    n_teachers: int,
) -> ReviewItem | None:
    item = db.scalar(select(ReviewItem).where(ReviewItem.label_set_frame_id == label_set_frame_id))
    if item is not None and item.status not in LIVE_REVIEW_ITEM:
        return item  # decided or superseded already (a re-run of an older job): history
    db.execute(
        update(ReviewItem)
        .where(
            ReviewItem.frame_id == frame_id,
            ReviewItem.status.in_(LIVE_REVIEW_ITEM),
            ReviewItem.label_set_frame_id != label_set_frame_id,
        )
        .values(status=ReviewItemStatus.SUPERSEDED.value, claimed_by=None, lease_expires_at=None)
        .execution_options(synchronize_session=False)
    )
    split = db.scalar(select(FrameRow.split).where(FrameRow.id == frame_id))
    if split != Split.UNLABELED:
        return None  # accepted or corrected while this frame was being labeled
    if item is None:
        item = ReviewItem(
            project_id=project_id, frame_id=frame_id, label_set_frame_id=label_set_frame_id
        )
        db.add(item)
    item.priority = frame_priority(stats, weights)
    item.stats = {**stats.as_dict(), "teachers": n_teachers}
    db.execute(
        update(FrameRow)
        .where(FrameRow.id == frame_id)
        .values(review_status=ReviewStatus.PENDING.value)
    )
    db.flush()
    return item


# ---------------------------------------------------------------------------- decisions
NEW_STATUS = {
    Decision.ACCEPT: ReviewStatus.ACCEPTED,
    Decision.REJECT: ReviewStatus.REJECTED,
    Decision.CORRECT: ReviewStatus.CORRECTED,
}


def held_by_other(item: ReviewItem, key_id: int, now: dt.datetime) -> bool:
    """Is ``item`` under a live lease of a reviewer other than ``key_id``?"""
    return (
        item.status == ReviewItemStatus.CLAIMED
        and item.claimed_by is not None
        and item.claimed_by != key_id
        and item.lease_expires_at is not None
        and item.lease_expires_at > now
    )


def refuse_superseded(db: Session, item: ReviewItem) -> None:
    """A :class:`ConflictError` (``superseded``, naming the frame's live item) for an item
    that a newer pseudo-label of its frame replaced."""
    if item.status != ReviewItemStatus.SUPERSEDED:
        return
    live = db.scalar(
        select(ReviewItem.id).where(
            ReviewItem.frame_id == item.frame_id, ReviewItem.status.in_(LIVE_REVIEW_ITEM)
        )
    )
    raise ConflictError(
        f"review item {item.id} was superseded by a newer pseudo-label of its frame",
        code="superseded",
        superseded_by=live,
    )


def claim(db: Session, item: ReviewItem, key_id: int, lease_s: float) -> ReviewItem:
    """Take (or extend) a lease of ``lease_s`` seconds on ``item`` for reviewer ``key_id``."""
    now = utcnow()
    refuse_superseded(db, item)
    if item.status == ReviewItemStatus.DECIDED:
        raise ConflictError(f"review item {item.id} is already decided", decision=item.decision)
    if held_by_other(item, key_id, now):
        until = item.lease_expires_at.isoformat() if item.lease_expires_at else None
        raise ConflictError(
            f"review item {item.id} is claimed by another reviewer", lease_expires_at=until
        )
    item.status = ReviewItemStatus.CLAIMED.value
    item.claimed_by = key_id
    item.lease_expires_at = now + dt.timedelta(seconds=lease_s)
    record(db, key_id, "review.claim", "review_item", item.id)
    db.flush()
    return item


def _claim_update(
    item_id: Any, key_id: Any, until: Any, project_id: Any | None, now: Any
) -> Update:
    """The conditional claim: live (not decided or superseded) and open, already
    ``key_id``'s or its lease ran out (and in ``project_id`` when given). The arguments are
    values or bound parameters."""
    q = (
        update(ReviewItem)
        .where(ReviewItem.id == item_id, ReviewItem.status.in_(LIVE_REVIEW_ITEM))
        .where(
            or_(
                ReviewItem.status != ReviewItemStatus.CLAIMED,
                ReviewItem.claimed_by.is_(None),
                ReviewItem.claimed_by == key_id,
                ReviewItem.lease_expires_at.is_(None),
                ReviewItem.lease_expires_at <= now,
            )
        )
        .values(status=ReviewItemStatus.CLAIMED.value, claimed_by=key_id, lease_expires_at=until)
    )
    return q.where(ReviewItem.project_id == project_id) if project_id is not None else q


def claim_if_free(
    db: Session, item_id: int, key_id: int, lease_s: float, project_id: int | None
) -> ReviewItem | None:
    """:func:`claim` as one conditional ``UPDATE ... RETURNING``: the claimed item when it
    is claimable by ``key_id`` (see :func:`_claim_update`); ``None`` otherwise, and the
    caller finds out why through :func:`claim`."""
    now = utcnow()
    until = now + dt.timedelta(seconds=lease_s)
    q = _claim_update(item_id, key_id, until, project_id, now).returning(ReviewItem)
    opts = {"synchronize_session": False, "populate_existing": True}
    item = db.scalars(q, execution_options=opts).first()
    if item is not None:
        record(db, key_id, "review.claim", "review_item", item.id)
    return item


# What a review item's response shows of its frame and label set, beside its own columns.
ITEM_VIEW_COLUMNS = (
    FrameRow.sequence_id,
    FrameRow.index.label("frame_index"),
    FrameRow.name.label("frame_name"),
    LabelSetFrame.label_set_id,
)


def item_view(db: Session, item_id: int) -> dict[str, Any] | None:
    """The review item's columns with :data:`ITEM_VIEW_COLUMNS`, in one joined read."""
    q = (
        select(*ReviewItem.__table__.c, *ITEM_VIEW_COLUMNS)
        .join(FrameRow, FrameRow.id == ReviewItem.frame_id)
        .join(LabelSetFrame, LabelSetFrame.id == ReviewItem.label_set_frame_id)
        .where(ReviewItem.id == item_id)
    )
    row = db.execute(q).mappings().first()
    return None if row is None else dict(row)


def _claim_view_statement(scoped: bool) -> Select[Any]:
    """:func:`claim_view`'s PostgreSQL statement over the bound parameters ``item_id``,
    ``key_id``, ``now``, ``until`` (and ``project_id`` when ``scoped``); their values here
    are placeholders (compiling the ``IN`` list needs values), a claim passes its own."""
    at = dt.datetime(2000, 1, 1, tzinfo=dt.UTC)
    key_id = bindparam("key_id", 0, type_=Integer)
    now = bindparam("now", at, type_=DateTime(timezone=True))
    claimed = (
        _claim_update(
            bindparam("item_id", 0, type_=Integer),
            key_id,
            bindparam("until", at, type_=DateTime(timezone=True)),
            bindparam("project_id", 0, type_=Integer) if scoped else None,
            now,
        )
        .returning(*ReviewItem.__table__.c)
        .cte("claimed")
    )
    audit = (
        insert(AuditLog)
        .from_select(
            ["actor_key_id", "action", "target_type", "target_id", "details", "at"],
            select(
                key_id,
                literal_column("'review.claim'"),
                literal_column("'review_item'"),
                cast(claimed.c.id, String),
                cast(literal_column("'{}'"), JSON),  # record()'s details: none
                now,
            ),
        )
        .cte("audit")
    )
    return (
        select(claimed, *ITEM_VIEW_COLUMNS)
        .add_cte(audit)
        .join(FrameRow, FrameRow.id == claimed.c.frame_id)
        .join(LabelSetFrame, LabelSetFrame.id == claimed.c.label_set_frame_id)
    )


def claim_view(
    db: Session, item_id: int, key_id: int, lease_s: float, project_id: int | None
) -> dict[str, Any] | None:
    """:func:`claim_if_free` and :func:`item_view` of the claimed item (the hot path of many
    reviewers); ``None`` when the item is not claimable by ``key_id``.

    On PostgreSQL it is one statement: the claim's ``UPDATE ... RETURNING`` in a CTE that
    feeds both the audit row's ``INSERT`` and the joined read, so a claim costs one round
    trip and no ORM objects. SQLite has no data-modifying CTEs: there it is the ORM claim
    and the joined read.
    """
    if db.get_bind().dialect.name != "postgresql":
        item = claim_if_free(db, item_id, key_id, lease_s, project_id)
        if item is None:
            return None
        db.flush()
        return item_view(db, item.id)
    scoped = project_id is not None
    now = utcnow()
    params = {
        "item_id": item_id,
        "key_id": key_id,
        "now": now,
        "until": now + dt.timedelta(seconds=lease_s),
        "project_id": project_id,
    }
    name = f"review.claim_view.{scoped}"
    build = lambda: _claim_view_statement(scoped)  # noqa: E731
    return first_precompiled(db, name, build, params)


def release(db: Session, item: ReviewItem, key_id: int, is_admin: bool) -> ReviewItem:
    """Give the lease back (only its holder or an admin); releasing an open item is a no-op."""
    if item.status == ReviewItemStatus.CLAIMED:
        if item.claimed_by != key_id and not is_admin:
            raise ConflictError(f"review item {item.id} is claimed by another reviewer")
        item.status = ReviewItemStatus.OPEN.value
        item.claimed_by = None
        item.lease_expires_at = None
        record(db, key_id, "review.release", "review_item", item.id)
    db.flush()
    return item


def checked_label(data: bytes, frame: FrameRow, cmap: ClassMap, name: str) -> npt.NDArray[Any]:
    """A corrected ``.label`` file as (N,) uint32 raw ids, checked against the frame's point
    count and the class map; :class:`InvalidError` naming ``name`` otherwise."""
    if len(data) % 4:
        raise InvalidError(
            f"{name}: {len(data)} bytes is not a multiple of 4 (uint32 labels)",
            code="label-size",
            member=name,
        )
    raw = np.frombuffer(data, dtype="<u4")
    if len(raw) != frame.point_count:
        raise InvalidError(
            f"{name}: {len(raw)} labels for {frame.point_count} points",
            code="label-count",
            member=name,
        )
    try:
        cmap.to_train(raw.astype(np.uint32), name)
    except DataError as exc:
        raise InvalidError(str(exc), code=exc.code, member=name) from None
    return raw


def _same_label(item: ReviewItem, label: bytes | None) -> bool:
    return label is not None and hashlib.sha256(label).hexdigest() == item.corrected_label_blob


def decide(
    db: Session,
    store: BlobStore,
    item: ReviewItem,
    decision: Decision,
    key_id: int,
    label: bytes | None = None,
    label_name: str = "label",
) -> ReviewItem:
    """Apply ``decision`` to ``item`` (locked by the caller) and its frame; audit-logged.

    ``label``: the corrected ``.label`` bytes, required for ``correct``. Does not commit.
    """
    now = utcnow()
    refuse_superseded(db, item)
    if item.status == ReviewItemStatus.DECIDED:
        if item.decision == decision and (decision != Decision.CORRECT or _same_label(item, label)):
            return item  # idempotent repeat
        raise ConflictError(
            f"review item {item.id} already decided: {item.decision}", decision=item.decision
        )
    if held_by_other(item, key_id, now):
        raise ConflictError(f"review item {item.id} is claimed by another reviewer")
    frame = db.get(FrameRow, item.frame_id, with_for_update=True)
    lsf = db.get(LabelSetFrame, item.label_set_frame_id)
    if frame is None or lsf is None:
        raise NotFoundError("frame of review item", item.id)
    if decision == Decision.CORRECT:
        if label is None:
            raise InvalidError("a correction needs the corrected .label file", field="file")
        project = db.get(Project, item.project_id)
        if project is None:
            raise NotFoundError("project", item.project_id)
        cmap = ClassMap.from_yaml_text(project.class_map_yaml, name=project.class_map_name)
        raw = checked_label(label, frame, cmap, label_name)
        blob = store.put_bytes(raw.astype("<u4").tobytes())
        item.corrected_label_blob = blob
        frame.label_blob, frame.split = blob, Split.LABELED.value
    elif decision == Decision.ACCEPT:
        frame.label_blob, frame.split = lsf.label_blob, Split.LABELED.value
    frame.review_status = NEW_STATUS[decision].value
    item.status, item.decision = ReviewItemStatus.DECIDED.value, Decision(decision).value
    item.decided_by, item.decided_at = key_id, now
    item.lease_expires_at = None
    record(
        db,
        key_id,
        f"review.{decision}",
        "review_item",
        item.id,
        frame_id=frame.id,
        label_set_frame_id=lsf.id,
    )
    return item
