"""Writing and reading label sets: the one path the worker and the tests use.

Per frame a label set stores three blobs: the labels as a SemanticKITTI ``.label`` file
(raw uint32 ids, so downloads are a byte copy), the confidences as ``.npy`` float32 ``(N,)``
and the teachers' votes as ``.npy`` uint32 ``(T, N)`` (raw id voted by each teacher). Writes
upsert by ``(label_set, frame)``, so re-running a job leaves the same rows and files.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.tables import FrameRow, LabelSet, LabelSetFrame
from app.storage import BlobStore


def create_label_set(
    session: Session,
    project_id: int,
    kind: str,
    *,
    model_version_id: int | None = None,
    job_id: int | None = None,
    params: dict[str, Any] | None = None,
) -> LabelSet:
    """Insert a label set row (``kind``: ``human`` or ``pseudo``) and flush to get its id."""
    row = LabelSet(
        project_id=project_id,
        kind=kind,
        model_version_id=model_version_id,
        job_id=job_id,
        params=params or {},
    )
    session.add(row)
    session.flush()
    return row


def frame_stats(
    labels: npt.NDArray[np.uint32],
    confidence: npt.NDArray[np.float32] | None,
    votes: npt.NDArray[np.uint32] | None,
    theta: float | None,
) -> dict[str, Any]:
    """Summary of one frame: mean confidence, coverage (share with ``c >= theta``),
    disagreement (share of points where the teachers' votes differ) and the semantic-id
    histogram ``{id: count}`` (instance bits dropped)."""
    sem = labels & np.uint32(0xFFFF)
    ids, counts = np.unique(sem, return_counts=True)
    stats: dict[str, Any] = {
        "class_histogram": {str(int(i)): int(c) for i, c in zip(ids, counts, strict=True)},
        "mean_confidence": None,
        "coverage": None,
        "disagreement": None,
    }
    if confidence is not None and confidence.size:
        stats["mean_confidence"] = float(confidence.mean())
        if theta is not None:
            stats["coverage"] = float((confidence >= theta).mean())
    if votes is not None and votes.ndim == 2 and votes.shape[1]:
        v = votes & np.uint32(0xFFFF)
        stats["disagreement"] = float((v != v[:1]).any(axis=0).mean())
    return stats


def write_label_set_frame(
    session: Session,
    store: BlobStore,
    label_set_id: int,
    frame_id: int,
    labels: npt.ArrayLike,
    confidence: npt.ArrayLike | None = None,
    votes: npt.ArrayLike | None = None,
    theta: float | None = None,
) -> LabelSetFrame:
    """Store one frame's labels in a label set (insert or replace).

    ``labels``: (N,) uint32 raw ids; ``confidence``: (N,) float32 in [0, 1];
    ``votes``: (T, N) uint32 raw ids (one row per teacher). N must equal the frame's point
    count. Raises ``ValueError`` on a shape mismatch.
    """
    frame = session.get(FrameRow, frame_id)
    if frame is None:
        raise ValueError(f"frame {frame_id} does not exist")
    lab = np.ascontiguousarray(labels, dtype="<u4").reshape(-1)
    n = frame.point_count
    if lab.shape != (n,):
        raise ValueError(f"labels have {lab.size} entries for {n} points")
    conf = None if confidence is None else np.ascontiguousarray(confidence, dtype="<f4").reshape(-1)
    if conf is not None and conf.shape != (n,):
        raise ValueError(f"confidence has {conf.size} entries for {n} points")
    vts = None if votes is None else np.ascontiguousarray(votes, dtype="<u4")
    if vts is not None:
        if vts.ndim == 1:  # a single teacher
            vts = vts.reshape(1, -1)
        if vts.ndim != 2 or vts.shape[1] != n:
            raise ValueError(f"votes must be (T, {n}), got {vts.shape}")
    stats = frame_stats(lab, conf, vts, theta)
    row = session.scalar(
        select(LabelSetFrame).where(
            LabelSetFrame.label_set_id == label_set_id, LabelSetFrame.frame_id == frame_id
        )
    )
    if row is None:
        row = LabelSetFrame(label_set_id=label_set_id, frame_id=frame_id)
        session.add(row)
    row.label_blob = store.put_bytes(lab.tobytes())
    row.confidence_blob = None if conf is None else store.put_array(conf)
    row.votes_blob = None if vts is None else store.put_array(vts)
    row.mean_confidence = stats["mean_confidence"]
    row.coverage = stats["coverage"]
    row.disagreement = stats["disagreement"]
    row.class_histogram = stats["class_histogram"]
    session.flush()
    return row


def read_labels(store: BlobStore, row: LabelSetFrame) -> npt.NDArray[np.uint32]:
    """(N,) uint32 raw ids of a label set frame."""
    return store.get_raw(row.label_blob, "<u4").astype(np.uint32)


def read_confidence(store: BlobStore, row: LabelSetFrame) -> npt.NDArray[np.float32] | None:
    """(N,) float32 confidences, or ``None`` when the label set has none (human labels)."""
    if row.confidence_blob is None:
        return None
    return store.get_array(row.confidence_blob).astype(np.float32)


IN_CHUNK = 5000  # ids per IN (...) list: well under every backend's parameter limit


def latest_pseudo(
    session: Session,
    frame_ids: list[int],
    model_version_id: int | None = None,
    label_set_id: int | None = None,
) -> dict[int, tuple[LabelSetFrame, LabelSet]]:
    """Per frame id, its newest pseudo label (optionally of one model version or label set)."""
    out: dict[int, tuple[LabelSetFrame, LabelSet]] = {}
    for start in range(0, len(frame_ids), IN_CHUNK):
        q = (
            select(LabelSetFrame, LabelSet)
            .join(LabelSet, LabelSetFrame.label_set_id == LabelSet.id)
            .where(
                LabelSet.kind == "pseudo",
                LabelSetFrame.frame_id.in_(frame_ids[start : start + IN_CHUNK]),
            )
            .order_by(LabelSet.created_at.desc(), LabelSet.id.desc())
        )
        if model_version_id is not None:
            q = q.where(LabelSet.model_version_id == model_version_id)
        if label_set_id is not None:
            q = q.where(LabelSet.id == label_set_id)
        for lsf, ls in session.execute(q).tuples():
            out.setdefault(lsf.frame_id, (lsf, ls))
    return out
