"""Pseudo-labeling a project, as small named steps.

:func:`pseudo_label_project` runs them for one job: load the promoted teachers
(:func:`promoted_teachers`, :func:`predictor`), choose theta (:func:`job_theta`), find or
create the job's label set (:func:`label_set_for_job`), the labeled class shares the rare
statistic needs (:func:`labeled_class_shares`), skip frames an earlier attempt stored,
then per frame infer and combine (:func:`label_frame`) and store it with its review item
(:func:`store_frame`). A re-run of the job leaves the same rows and files.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.labelsets import write_label_set_frame
from app.db.tables import LabelSet, LabelSetFrame, ModelVersion
from app.enums import LabelSetKind, ModelRole, Split
from app.loop.jobs import JobContext, JobFailedError
from app.loop.materialize import FrameInfo, ProjectView, SequenceView
from app.loop.project import ProjectConf, job_store
from app.loop.review import (
    class_frequencies,
    project_weights,
    review_stats,
    upsert_review_item,
)
from app.loop.training import validation_refs
from app.storage import BlobStore
from models.class_balance import label_counts
from models.concordance import PseudoLabels, apply_threshold, concordance
from models.inference import Predictor, teacher_probs
from models.sequence import Sequence
from models.theta_choice import choose_theta

# Loaded networks of this process, by checkpoint blob id: a model is loaded once and
# reused for every frame and every later job (checkpoints are immutable blobs).
_PREDICTORS: dict[str, Predictor] = {}
_MAX_CACHED = 16


def predictor(store: BlobStore, blob_id: str, device: str) -> Predictor:
    """The network of checkpoint ``blob_id``, loaded once per process."""
    hit = _PREDICTORS.get(blob_id)
    if hit is None:
        if len(_PREDICTORS) >= _MAX_CACHED:
            _PREDICTORS.pop(next(iter(_PREDICTORS)))
        hit = _PREDICTORS[blob_id] = Predictor.load(store.path(blob_id), device=device)
    return hit


def promoted_teachers(db: Session, project_id: int) -> list[ModelVersion]:
    """The project's promoted teachers with a checkpoint, by window."""
    q = select(ModelVersion).where(
        ModelVersion.project_id == project_id,
        ModelVersion.role == ModelRole.TEACHER,
        ModelVersion.checkpoint_blob.is_not(None),
        ModelVersion.promoted.is_(True),
    )
    return sorted(db.scalars(q).all(), key=lambda m: (m.window_past, m.window_future))


def job_theta(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, store: BlobStore, nets: list[Predictor]
) -> tuple[float, dict[str, Any] | None]:
    """The project's theta, or with job param ``target_precision`` the lowest theta whose
    pseudo-labels on the frozen validation split reach that precision (and its record)."""
    target = ctx.job.params.get("target_precision")
    if target is None:
        return conf.theta, None
    val = validation_refs(view, store)
    if not val:
        raise JobFailedError("target_precision needs labeled validation frames (none are set)")
    choice = choose_theta(nets, val, float(target), lam=conf.lam)
    ctx.log.info("theta %s chosen for precision %s on %d frames", choice.theta, target, len(val))
    return choice.theta, choice.describe()


def label_set_for_job(
    db: Session,
    project_id: int,
    job_id: int,
    teachers: list[ModelVersion],
    lam: float,
    theta: float,
    theta_choice: dict[str, Any] | None,
) -> int:
    """The job's pseudo label set (found by job id, so a re-run reuses it); its id."""
    ls = db.scalar(select(LabelSet).where(LabelSet.job_id == job_id))
    if ls is None:
        ls = LabelSet(
            project_id=project_id,
            kind=LabelSetKind.PSEUDO.value,
            job_id=job_id,
            model_version_id=teachers[0].id,
            params={
                "lambda": lam,
                "theta": theta,
                **({"theta_choice": theta_choice} if theta_choice else {}),
                "method": "concordance",
                "teachers": [t.id for t in teachers],
                "n_teachers": len(teachers),
            },
        )
        db.add(ls)
        db.flush()
    return int(ls.id)


def labeled_class_shares(
    store: BlobStore, conf: ProjectConf, view: ProjectView
) -> npt.NDArray[np.float64]:
    """(K,) share of each training id among the labeled points of ``D^l`` (ignore: 0)."""
    labels = (
        conf.classmap.to_train(store.get_raw(f.label_blob, "<u4").astype(np.uint32))
        for _seq, f in view.frames(Split.LABELED)
        if f.label_blob
    )
    counts = label_counts(labels, conf.classmap.num_classes)
    counts[0] = 0  # the ignore class is never "rare"
    return class_frequencies(counts)


@dataclass(frozen=True)
class LabeledFrame:
    """One frame's combined pseudo-labels: ``pl`` before the theta cut, ``raw`` (N,) uint32
    raw ids after it (0 = don't care)."""

    pl: PseudoLabels
    raw: npt.NDArray[np.uint32]


def label_frame(
    nets: list[Predictor], seq: SequenceView, f: FrameInfo, conf: ProjectConf, theta: float
) -> LabeledFrame:
    """Infer every teacher on the frame's window and combine them by concordance."""
    past, future = max(n.past for n in nets), max(n.future for n in nets)
    sequence = Sequence(seq.root)
    window = sequence.window(sequence.frame_names.index(f.name), past, future)
    # one voxel subsampling and neighbour search shared by the teachers (the CPU cost)
    probs = np.stack(teacher_probs(nets, window))  # (T, P, K)
    pl = concordance(probs, lam=conf.lam, theta=None)
    thr = apply_threshold(pl, theta, num_classes=probs.shape[2])
    raw = np.where(thr.label == 0, 0, conf.classmap.to_raw(thr.label)).astype(np.uint32)
    return LabeledFrame(pl, raw)


def store_frame(
    db: Session,
    store: BlobStore,
    project_id: int,
    label_set_id: int,
    frame_id: int,
    labeled: LabeledFrame,
    theta: float,
    n_teachers: int,
    review: dict[str, Any],
    class_shares: npt.NDArray[np.float64],
    rare_freq: float,
) -> None:
    """Write the frame into the label set and (re)rank its review item."""
    pl = labeled.pl
    # votes: (P,) uint8 agreement counts, the same file `concord pseudo-label` writes.
    lsf = write_label_set_frame(
        db,
        store,
        label_set_id,
        frame_id,
        labeled.raw,
        pl.confidence,
        pl.votes,
        theta,
        n_teachers=n_teachers,
    )
    stats = review_stats(
        pl.label, pl.confidence, pl.votes, n_teachers, theta, class_shares, rare_freq
    )
    upsert_review_item(db, project_id, frame_id, lsf.id, stats, project_weights(review), n_teachers)


def pseudo_label_project(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, teachers: list[ModelVersion]
) -> dict[str, Any]:
    """Pseudo-label every ``D^u`` frame of ``view`` with ``teachers``; returns a summary."""
    if not teachers:
        raise JobFailedError("no promoted teachers: run train_teachers (or retrain) first")
    store = job_store(ctx)
    nets = [predictor(store, str(t.checkpoint_blob), ctx.settings.device) for t in teachers]
    theta, theta_choice = job_theta(ctx, conf, view, store, nets)
    with ctx.session() as db:
        label_set_id = label_set_for_job(
            db, ctx.job.project_id, ctx.job.id, teachers, conf.lam, theta, theta_choice
        )
        done_ids = set(
            db.scalars(
                select(LabelSetFrame.frame_id).where(LabelSetFrame.label_set_id == label_set_id)
            ).all()
        )
    shares = labeled_class_shares(store, conf, view)
    rare = float(conf.review.get("rare_class_freq", ctx.settings.review_rare_class_freq))
    todo = list(view.frames(Split.UNLABELED))
    points = kept = 0
    for i, (seq, f) in enumerate(todo):
        ctx.progress("pseudo_label", i, len(todo))
        if f.frame_id in done_ids:  # stored by an earlier attempt of this job
            continue
        labeled = label_frame(nets, seq, f, conf, theta)
        with ctx.session() as db:
            store_frame(
                db,
                store,
                ctx.job.project_id,
                label_set_id,
                f.frame_id,
                labeled,
                theta,
                len(nets),
                conf.review,
                shares,
                rare,
            )
        points += len(labeled.raw)
        kept += int((labeled.raw != 0).sum())
    ctx.progress("pseudo_label", len(todo), len(todo))
    return {
        "label_set_id": label_set_id,
        "frames": len(todo),
        "teachers": [t.id for t in teachers],
        "coverage_new_frames": kept / points if points else None,
        "theta": theta,
        "theta_choice": theta_choice,
    }
