"""Pseudo-labeling a project, as small named steps.

A job plans once (:func:`plan_label_set`: the promoted teachers, theta, the labeled class
shares the rare statistic needs, all recorded in the job's label set), labels frames
(:func:`label_frames`: per frame infer and combine, :func:`label_frame`, and store it,
:func:`store_frame`) and at the end opens the review items of every frame at once
(:func:`finish_labeling`). A fanned-out job (:mod:`app.loop.chunks`) labels its frames in
chunks on many workers, each chunk reading the plan back from the label set; a retraining
labels in its own process (:func:`pseudo_label_project`). A re-run leaves the same rows and
files: the label set is found by job id, frames upsert by ``(label set, frame)``.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.labelsets import write_label_set_frame
from app.db.tables import LabelSet, ModelVersion
from app.enums import LabelSetKind, ModelRole, Split
from app.loop.jobs import JobContext, JobFailedError
from app.loop.materialize import FrameInfo, ProjectView, SequenceView
from app.loop.project import ProjectConf, job_store
from app.loop.review import (
    FrameStats,
    class_frequencies,
    project_weights,
    review_stats,
    upsert_review_item,
)
from app.loop.training import validation_refs
from app.storage import BlobStore
from models.calibration import ConfidenceMap
from models.class_balance import label_counts
from models.concordance import PseudoLabels, apply_threshold
from models.inference import Predictor, combine, teacher_probs
from models.sequence import Sequence
from models.theta_choice import choose_theta

log = logging.getLogger("concord.worker")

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
        # one line per load: the fan-out tests count them per worker process
        log.info("model %s loaded in process %d", blob_id[:12], os.getpid())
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
    pseudo-labels on the frozen validation split reach that precision, in the unit of the
    confidence map fitted on the same frames (the record holds both)."""
    target = ctx.job.params.get("target_precision")
    if target is None:
        return conf.theta, None
    val = validation_refs(view, store)
    if not val:
        raise JobFailedError("target_precision needs labeled validation frames (none are set)")
    choice = choose_theta(nets, val, float(target), lam=conf.lam, calibrate=True)
    ctx.log.info("theta %s chosen for precision %s on %d frames", choice.theta, target, len(val))
    return choice.theta, choice.describe()


def label_set_for_job(
    db: Session,
    project_id: int,
    job_id: int,
    teachers: list[ModelVersion],
    params: dict[str, Any],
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
                **params,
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
class LabelingPlan:
    """What every chunk of a pseudo-label job labels with, as its label set records it."""

    label_set_id: int
    teacher_ids: list[int]
    teacher_blobs: list[str]
    theta: float
    theta_choice: dict[str, Any] | None
    class_shares: npt.NDArray[np.float64]
    rare_freq: float

    @property
    def confidence_map(self) -> ConfidenceMap | None:
        """The map of ``c`` chosen with theta on the validation split; None: raw ``c``."""
        d = (self.theta_choice or {}).get("confidence_map")
        return None if d is None else ConfidenceMap.from_dict(d)


def plan_label_set(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, teachers: list[ModelVersion]
) -> LabelingPlan:
    """Choose theta, count the labeled class shares and create the job's label set."""
    if not teachers:
        raise JobFailedError("no promoted teachers: run train_teachers (or retrain) first")
    store = job_store(ctx)
    theta, theta_choice = conf.theta, None
    if ctx.job.params.get("target_precision") is not None:
        nets = [predictor(store, str(t.checkpoint_blob), ctx.settings.device) for t in teachers]
        theta, theta_choice = job_theta(ctx, conf, view, store, nets)
    shares = labeled_class_shares(store, conf, view)
    rare = float(conf.review.get("rare_class_freq", ctx.settings.review_rare_class_freq))
    params = {
        "lambda": conf.lam,
        "theta": theta,
        **({"theta_choice": theta_choice} if theta_choice else {}),
        "class_shares": [float(x) for x in shares],
        "rare_class_freq": rare,
    }
    with ctx.session() as db:
        label_set_for_job(db, ctx.job.project_id, ctx.job.id, teachers, params)
        return labeling_plan(db, ctx.job.id)


def labeling_plan(db: Session, job_id: int) -> LabelingPlan:
    """The plan of pseudo-label job ``job_id``, read back from its label set."""
    ls = db.scalar(select(LabelSet).where(LabelSet.job_id == job_id))
    if ls is None:
        raise JobFailedError(f"job {job_id} has no label set (its plan was never written)")
    p = dict(ls.params or {})
    ids = [int(t) for t in p["teachers"]]
    blobs = dict(
        db.execute(
            select(ModelVersion.id, ModelVersion.checkpoint_blob).where(ModelVersion.id.in_(ids))
        ).all()
    )
    if any(blobs.get(t) is None for t in ids):
        raise JobFailedError("a teacher of this pseudo-label job was deleted")
    return LabelingPlan(
        int(ls.id),
        ids,
        [str(blobs[t]) for t in ids],
        float(p["theta"]),
        p.get("theta_choice"),
        np.asarray(p.get("class_shares", []), dtype=np.float64),
        float(p.get("rare_class_freq", 0.01)),
    )


@dataclass(frozen=True)
class LabeledFrame:
    """One frame's combined pseudo-labels: ``pl`` before the theta cut, ``raw`` (N,) uint32
    raw ids after it (0 = don't care)."""

    pl: PseudoLabels
    raw: npt.NDArray[np.uint32]


def label_frame(
    nets: list[Predictor],
    seq: SequenceView,
    f: FrameInfo,
    conf: ProjectConf,
    theta: float,
    confidence_map: ConfidenceMap | None = None,
) -> LabeledFrame:
    """Infer every teacher on the frame's window and combine them by concordance; with a
    ``confidence_map`` the stored and thresholded ``c`` is the mapped one."""
    past, future = max(n.past for n in nets), max(n.future for n in nets)
    sequence = Sequence(seq.root)
    window = sequence.window(sequence.frame_names.index(f.name), past, future)
    # one voxel subsampling and neighbour search shared by the teachers (the CPU cost)
    probs = np.stack(teacher_probs(nets, window))  # (T, P, K)
    pl = combine(probs, "concordance", conf.lam, None, confidence_map=confidence_map)
    thr = apply_threshold(pl, theta, num_classes=probs.shape[2])
    raw = np.where(thr.label == 0, 0, conf.classmap.to_raw(thr.label)).astype(np.uint32)
    return LabeledFrame(pl, raw)


def store_frame(
    db: Session,
    store: BlobStore,
    plan: LabelingPlan,
    frame_id: int,
    labeled: LabeledFrame,
) -> dict[str, Any]:
    """Write the frame into the label set; what its review item needs (opened by
    :func:`finish_labeling`) and its point counts."""
    pl = labeled.pl
    n = len(plan.teacher_ids)
    # votes: (P,) uint8 agreement counts, the same file `concord pseudo-label` writes.
    lsf = write_label_set_frame(
        db, store, plan.label_set_id, frame_id, labeled.raw, pl.confidence, pl.votes,
        plan.theta, n_teachers=n,
    )  # fmt: skip
    stats = review_stats(
        pl.label, pl.confidence, pl.votes, n, plan.theta, plan.class_shares, plan.rare_freq
    )
    return {
        "frame_id": frame_id,
        "label_set_frame_id": int(lsf.id),
        "stats": stats.as_dict(),
        "points": len(labeled.raw),
        "kept": int((labeled.raw != 0).sum()),
    }


def label_frames(
    ctx: JobContext,
    conf: ProjectConf,
    plan: LabelingPlan,
    frames: list[tuple[SequenceView, FrameInfo]],
) -> list[dict[str, Any]]:
    """Label and store ``frames`` (progress in frames); one :func:`store_frame` record each.
    The teachers come from this process's cache (loaded once per checkpoint)."""
    store = job_store(ctx)
    nets = [predictor(store, b, ctx.settings.device) for b in plan.teacher_blobs]
    cmap = plan.confidence_map
    out = []
    for i, (seq, f) in enumerate(frames):
        ctx.progress("pseudo_label", i, len(frames))
        labeled = label_frame(nets, seq, f, conf, plan.theta, cmap)
        with ctx.session() as db:
            out.append(store_frame(db, store, plan, f.frame_id, labeled))
    ctx.progress("pseudo_label", len(frames), len(frames))
    return out


def finish_labeling(
    db: Session, project_id: int, conf: ProjectConf, plan: LabelingPlan,
    frames: list[dict[str, Any]],
) -> dict[str, Any]:  # fmt: skip
    """Open (or re-rank) the review item of every labeled frame; the job's summary."""
    weights = project_weights(conf.review)
    n = len(plan.teacher_ids)
    for fr in frames:
        st = fr["stats"]
        stats = FrameStats(**{**st, "points": int(st["points"])})
        upsert_review_item(
            db, project_id, int(fr["frame_id"]), int(fr["label_set_frame_id"]), stats, weights, n
        )
    points = sum(int(fr["points"]) for fr in frames)
    kept = sum(int(fr["kept"]) for fr in frames)
    return {
        "label_set_id": plan.label_set_id,
        "frames": len(frames),
        "teachers": plan.teacher_ids,
        "coverage_new_frames": kept / points if points else None,
        "theta": plan.theta,
        "theta_choice": plan.theta_choice,
    }


def pseudo_label_project(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, teachers: list[ModelVersion]
) -> dict[str, Any]:
    """Pseudo-label every ``D^u`` frame of ``view`` with ``teachers`` in this process (a
    retraining); returns the summary."""
    plan = plan_label_set(ctx, conf, view, teachers)
    frames = label_frames(ctx, conf, plan, list(view.frames(Split.UNLABELED)))
    with ctx.session() as db:
        return finish_labeling(db, ctx.job.project_id, conf, plan, frames)
