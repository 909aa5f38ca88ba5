"""Integrity of the database and the blob store (``concord admin check``).

:func:`check` reads everything and reports :class:`Finding` s; it changes nothing.
:func:`repair` applies the safe fixes to a check's findings: it deletes orphan blobs (no
row refers to them, and they are older than the grace period, so no upload in flight can
still adopt them) and releases review leases that have expired. Everything else (a
missing or corrupt blob, a half-written label set, a review item that disagrees with its
frame) needs a person, and is only reported.

Invariants:

* every blob a row refers to exists, and its sha256 is its id (``missing-blob``,
  ``corrupt-blob``);
* every stored blob is referred to by a row (``orphan-blob``; a job result refers to the
  blobs it names, e.g. an export's zip, and a chunk of a queued or running job to those
  of its result, e.g. an export chunk's part; a finished job's parts are scratch);
* a frame's scan holds ``16 * point_count`` bytes and has points, its human label
  ``4 * point_count`` (``frame-size``, ``empty-frame``); a sequence's frames are indexed
  ``0..frame_count-1`` (``sequence-frames``);
* label sets are complete: each frame's pseudo-labels have one label per point
  (``label-set-frame``), and a label set whose job succeeded holds every frame the job
  reports (``label-set-incomplete``);
* review items agree with frame states: a frame's ``review_status`` is its newest item's
  (``pending`` while open or claimed, else the decision's), at most one item of a frame
  is undecided, an accepted frame carries the accepted labels, and an item belongs to its
  frame's project (``review-state``); a claim whose lease ran out is ``stale-lease``.
"""

from __future__ import annotations

import datetime as dt
import re
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.db.tables import (
    FrameRow,
    Job,
    JobChunk,
    LabelSet,
    LabelSetFrame,
    ModelVersion,
    ReviewItem,
    SequenceRow,
)
from app.enums import ACTIVE_JOB, LIVE_REVIEW_ITEM
from app.storage import BlobNotFoundError, BlobStore, sha256_file

BLOB_ID = re.compile(r"^[0-9a-f]{64}$")
DEFAULT_GRACE_S = 3600.0  # an upload moves its blobs in shortly before its rows commit
DECIDED_STATUS = {"accept": "accepted", "reject": "rejected", "correct": "corrected"}


@dataclass(frozen=True)
class Finding:
    """One broken invariant: ``kind`` (see the module docstring), what it concerns, why."""

    kind: str
    subject: str
    detail: str
    repairable: bool = False

    def line(self) -> str:
        fix = " (repairable)" if self.repairable else ""
        return f"{self.kind}: {self.subject}: {self.detail}{fix}"


@dataclass
class Report:
    findings: list[Finding] = field(default_factory=list)
    blobs_checked: int = 0
    rows_checked: int = 0

    def add(self, kind: str, subject: str, detail: str, repairable: bool = False) -> None:
        self.findings.append(Finding(kind, subject, detail, repairable))

    @property
    def ok(self) -> bool:
        return not self.findings


# ---------------------------------------------------------------------------- references
def _blob_ids(value: Any) -> Iterator[str]:
    """Every blob id (64 lowercase hex) anywhere in a JSON value (job results)."""
    if isinstance(value, str):
        if BLOB_ID.match(value):
            yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _blob_ids(v)
    elif isinstance(value, list):
        for v in value:
            yield from _blob_ids(v)


def referenced_blobs(session: Session) -> dict[str, str]:
    """``{blob id: the first row that refers to it}`` over every table that stores blobs."""
    refs: dict[str, str] = {}

    def note(blob: str | None, owner: str) -> None:
        if blob:
            refs.setdefault(blob, owner)

    for sid, *blobs in session.execute(
        select(
            SequenceRow.id, SequenceRow.calib_blob, SequenceRow.poses_blob, SequenceRow.times_blob
        )
    ):
        for blob in blobs:
            note(blob, f"sequence {sid}")
    for sid, index, scan, label in session.execute(
        select(FrameRow.sequence_id, FrameRow.index, FrameRow.scan_blob, FrameRow.label_blob)
    ):
        note(scan, f"sequence {sid} frame {index}")
        note(label, f"sequence {sid} frame {index}")
    for lsid, fid, *blobs in session.execute(
        select(
            LabelSetFrame.label_set_id,
            LabelSetFrame.frame_id,
            LabelSetFrame.label_blob,
            LabelSetFrame.confidence_blob,
            LabelSetFrame.votes_blob,
        )
    ):
        for blob in blobs:
            note(blob, f"label set {lsid} frame id {fid}")
    for mid, blob in session.execute(select(ModelVersion.id, ModelVersion.checkpoint_blob)):
        note(blob, f"model version {mid}")
    for iid, blob in session.execute(select(ReviewItem.id, ReviewItem.corrected_label_blob)):
        note(blob, f"review item {iid}")
    for jid, result in session.execute(select(Job.id, Job.result)):
        for blob in _blob_ids(result or {}):
            note(blob, f"job {jid}")
    live_chunks = (
        select(JobChunk.job_id, JobChunk.index, JobChunk.result)
        .join(Job, Job.id == JobChunk.job_id)
        .where(Job.status.in_(ACTIVE_JOB))
    )
    for jid, index, result in session.execute(live_chunks):
        for blob in _blob_ids(result or {}):
            note(blob, f"job {jid} chunk {index}")
    return refs


# ---------------------------------------------------------------------------- checks
def check_blobs(
    session: Session,
    store: BlobStore,
    report: Report,
    *,
    verify_hashes: bool = True,
    grace_s: float = DEFAULT_GRACE_S,
    now_s: float | None = None,
) -> None:
    """Referenced blobs exist (and hash to their id); stored blobs are referenced."""
    refs = referenced_blobs(session)
    stored = set(store.list_ids())
    report.blobs_checked = len(stored)
    for blob, owner in sorted(refs.items()):
        if blob not in stored:
            report.add("missing-blob", owner, f"blob {blob} is not in the store")
        elif verify_hashes and sha256_file(store.path(blob)) != blob:
            report.add("corrupt-blob", owner, f"blob {blob}: its bytes do not hash to its id")
    cutoff = (time.time() if now_s is None else now_s) - grace_s
    for blob in sorted(stored - set(refs)):
        try:
            young = store.path(blob).stat().st_mtime > cutoff
        except FileNotFoundError:  # removed meanwhile
            continue
        if not young:
            report.add("orphan-blob", blob, "no row refers to it", repairable=True)


def _size(store: BlobStore, blob: str | None) -> int | None:
    """Bytes of a blob; ``None`` when it is absent (reported as missing-blob)."""
    if blob is None:
        return None
    try:
        return store.size(blob)
    except BlobNotFoundError:
        return None


def check_frames(session: Session, store: BlobStore, report: Report) -> None:
    """Scan and label sizes agree with point counts; sequences are indexed 0..F-1."""
    indices: dict[int, list[int]] = defaultdict(list)
    for f in session.scalars(select(FrameRow).order_by(FrameRow.sequence_id, FrameRow.index)):
        report.rows_checked += 1
        subject = f"sequence {f.sequence_id} frame {f.index}"
        indices[f.sequence_id].append(f.index)
        if f.point_count <= 0:
            report.add("empty-frame", subject, "frame has no points")
        scan = _size(store, f.scan_blob)
        if scan is not None and scan != 16 * f.point_count:
            report.add("frame-size", subject, f"scan of {scan} bytes for {f.point_count} points")
        label = _size(store, f.label_blob)
        if label is not None and label != 4 * f.point_count:
            report.add("frame-size", subject, f"label of {label} bytes for {f.point_count} points")
    for seq in session.scalars(select(SequenceRow)):
        got = indices.get(seq.id, [])
        if got != list(range(seq.frame_count)):
            report.add(
                "sequence-frames",
                f"sequence {seq.id}",
                f"frame_count {seq.frame_count} but frames indexed {_ranges(got)}",
            )


def _ranges(values: list[int]) -> str:
    if not values:
        return "(none)"
    return f"{values[0]}..{values[-1]} ({len(values)} frames)"


def check_label_sets(session: Session, store: BlobStore, report: Report) -> None:
    """Pseudo-labels cover each frame's points; a succeeded job's label set is whole."""
    counts: dict[int, int] = defaultdict(int)
    rows = session.execute(
        select(LabelSetFrame, FrameRow).join(FrameRow, LabelSetFrame.frame_id == FrameRow.id)
    )
    for lsf, frame in rows:
        report.rows_checked += 1
        counts[lsf.label_set_id] += 1
        size = _size(store, lsf.label_blob)
        if size is not None and size != 4 * frame.point_count:
            report.add(
                "label-set-frame",
                f"label set {lsf.label_set_id} sequence {frame.sequence_id} frame {frame.index}",
                f"{size // 4} labels for {frame.point_count} points",
            )
    for ls, job in session.execute(
        select(LabelSet, Job).join(Job, LabelSet.job_id == Job.id).where(Job.status == "succeeded")
    ):
        expected = (job.result or {}).get("frames")
        if isinstance(expected, int) and counts.get(ls.id, 0) < expected:
            report.add(
                "label-set-incomplete",
                f"label set {ls.id}",
                f"job {job.id} succeeded with {expected} frames but the set holds "
                f"{counts.get(ls.id, 0)}",
            )


def check_review(session: Session, report: Report, now: dt.datetime) -> None:
    """Review items agree with their frames; expired claims are stale leases."""
    by_frame: dict[int, list[ReviewItem]] = defaultdict(list)
    for item in session.scalars(select(ReviewItem).order_by(ReviewItem.id)):
        report.rows_checked += 1
        by_frame[item.frame_id].append(item)
        if item.status == "claimed" and (
            item.lease_expires_at is None or item.lease_expires_at <= now
        ):
            report.add(
                "stale-lease",
                f"review item {item.id}",
                f"claimed by key {item.claimed_by}, lease expired {item.lease_expires_at}",
                repairable=True,
            )
    frames = {
        f.id: (f, project)
        for f, project in session.execute(
            select(FrameRow, SequenceRow.project_id)
            .join(SequenceRow, FrameRow.sequence_id == SequenceRow.id)
            .where(
                FrameRow.id.in_(select(ReviewItem.frame_id)) | (FrameRow.review_status != "none")
            )
        )
    }
    lsf_labels = {
        lsf_id: blob
        for lsf_id, blob in session.execute(
            select(LabelSetFrame.id, LabelSetFrame.label_blob).join(
                ReviewItem, ReviewItem.label_set_frame_id == LabelSetFrame.id
            )
        )
    }
    for frame_id, (frame, project) in frames.items():
        subject = f"sequence {frame.sequence_id} frame {frame.index}"
        items = by_frame.get(frame_id, [])
        if not items:
            report.add(
                "review-state", subject, f"review_status {frame.review_status} without items"
            )
            continue
        # superseded items are closed: only open/claimed ones count as live
        live = [i.id for i in items if i.status in LIVE_REVIEW_ITEM]
        if len(live) > 1:
            report.add("review-state", subject, f"{len(live)} live items {live}")
        newest = items[-1]
        want = (
            "pending" if newest.status != "decided" else DECIDED_STATUS.get(newest.decision or "")
        )
        if frame.review_status != want:
            report.add(
                "review-state",
                subject,
                f"review_status {frame.review_status} but its newest item {newest.id} is "
                f"{newest.status}" + (f" ({newest.decision})" if newest.decision else ""),
            )
        if newest.decision == "accept" and frame.label_blob != lsf_labels.get(
            newest.label_set_frame_id
        ):
            report.add(
                "review-state", subject, f"accepted item {newest.id}'s labels not the frame's"
            )
        for item in items:
            if item.project_id != project:
                report.add(
                    "review-state",
                    f"review item {item.id}",
                    f"in project {item.project_id}, its frame in project {project}",
                )


def check(
    session: Session,
    store: BlobStore,
    *,
    verify_hashes: bool = True,
    grace_s: float = DEFAULT_GRACE_S,
    now: dt.datetime | None = None,
) -> Report:
    """Every invariant of the module docstring over the whole database and store."""
    when = now or dt.datetime.now(dt.UTC)
    report = Report()
    check_blobs(
        session,
        store,
        report,
        verify_hashes=verify_hashes,
        grace_s=grace_s,
        now_s=when.timestamp(),
    )
    check_frames(session, store, report)
    check_label_sets(session, store, report)
    check_review(session, report, when)
    return report


# ---------------------------------------------------------------------------- repair
def repair(session: Session, store: BlobStore, report: Report) -> list[Finding]:
    """Apply the safe fixes to ``report``'s repairable findings; returns those fixed.

    Orphans are checked again just before deletion (a row may have come to refer to one
    since the check); the caller commits the released leases.
    """
    fixed: list[Finding] = []
    orphans = [f for f in report.findings if f.kind == "orphan-blob"]
    if orphans:
        still = set(referenced_blobs(session))
        for f in orphans:
            if f.subject not in still and store.delete(f.subject):
                fixed.append(f)
    for f in report.findings:
        if f.kind == "stale-lease":
            item_id = int(f.subject.rsplit(" ", 1)[1])
            done = session.execute(
                update(ReviewItem)
                .where(ReviewItem.id == item_id, ReviewItem.status == "claimed")
                .values(status="open", claimed_by=None, lease_expires_at=None)
            )
            if getattr(done, "rowcount", 0):
                fixed.append(f)
    return fixed
