"""What each job type does, as a body ``(ctx) -> result dict`` over the domain steps; the
worker registers one Celery task per body (``worker/tasks.py``).

Idempotency (a job may run twice: reconciler, redelivery, retry): model versions are
upserted by ``(job, role, window)``, the label set of a job is found by its job id, label
set frames by ``(label set, frame)`` and review items by label set frame; blobs are
content-addressed. A re-run therefore leaves the same rows and files, and frames already
stored by an earlier attempt are skipped (a killed pseudo-label job resumes).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import select

from app.db.labelsets import latest_complete_pseudo_set
from app.db.tables import LabelSetFrame, ModelVersion
from app.enums import JobType, ModelRole, ReviewStatus, Split
from app.loop.export import plan_export, project_sequences, stream_zip
from app.loop.jobs import JobContext, JobFailedError
from app.loop.materialize import ProjectView, blob_path
from app.loop.project import ProjectConf, job_store, with_view
from app.loop.pseudo_label import predictor, promoted_teachers, pseudo_label_project
from app.loop.retrain import promote
from app.loop.training import human_refs, train_and_register, validation_refs
from app.storage import BlobStore
from models.checkpoint import Checkpoint, load_checkpoint
from models.dataset import FrameRef
from models.networks.config import NetworkConfig
from models.sequence import Sequence


def _promote(ctx: JobContext, role: ModelRole, ids: list[int]) -> dict[str, Any]:
    with ctx.session() as db:
        return promote(db, ctx.job.project_id, role, ids, ctx.settings.promotion_min_gain)


def _teachers(ctx: JobContext) -> list[ModelVersion]:
    with ctx.session() as db:
        return promoted_teachers(db, ctx.job.project_id)


def _latest_label_set(ctx: JobContext) -> int | None:
    """The newest pseudo label set whose job succeeded: a cancelled, failed or still running
    pseudo_label job's set holds only some frames and must not train a student or export."""
    with ctx.session() as db:
        return latest_complete_pseudo_set(db, ctx.job.project_id)


def train_teachers_step(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> list[int]:
    """One teacher per range of the project on ``D^l``; their model version ids."""
    store = job_store(ctx)
    data, val = human_refs(view), validation_refs(view, store)
    if not data:
        raise JobFailedError("no labeled frames (D^l is empty): mark frames labeled first")
    ids = []
    for n in conf.teacher_ranges:
        net = NetworkConfig(num_classes=conf.classmap.num_classes, past=n, future=n)
        ids.append(
            train_and_register(
                ctx,
                store,
                ModelRole.TEACHER,
                f"teacher -{n}:{n}",
                net,
                data,
                val,
                conf.classmap,
                {"train_frames": len(data)},
            )
        )
    return ids


def _warm_start(ctx: JobContext, store: BlobStore) -> tuple[int, Checkpoint] | None:
    """The promoted student (id, checkpoint) when the job asks for a warm start (param
    ``warm_start``); None otherwise or when no student is promoted yet."""
    if not ctx.job.params.get("warm_start"):
        return None
    with ctx.session() as db:
        row = db.execute(
            select(ModelVersion.id, ModelVersion.checkpoint_blob)
            .where(
                ModelVersion.project_id == ctx.job.project_id,
                ModelVersion.role == ModelRole.STUDENT,
                ModelVersion.promoted.is_(True),
                ModelVersion.checkpoint_blob.is_not(None),
            )
            .order_by(ModelVersion.id.desc())
            .limit(1)
        ).first()
    if row is None:
        return None
    return int(row[0]), load_checkpoint(store.path(str(row[1])))


def pseudo_refs(
    ctx: JobContext, view: ProjectView, store: BlobStore, label_set_id: int
) -> list[FrameRef]:
    """``D^p``: pseudo-labeled frames of the label set still in ``D^u`` and not rejected,
    with their confidence files (the student loss weighs each point by it)."""
    with ctx.session() as db:
        rows = db.execute(
            select(
                LabelSetFrame.frame_id, LabelSetFrame.label_blob, LabelSetFrame.confidence_blob
            ).where(LabelSetFrame.label_set_id == label_set_id)
        ).all()
    by_frame = {int(r[0]): (r[1], r[2]) for r in rows}
    return [
        FrameRef(
            seq.root,
            f.index,
            blob_path(store, by_frame[f.frame_id][0]),
            blob_path(store, by_frame[f.frame_id][1]),
        )
        for seq, f in view.frames(Split.UNLABELED)
        if f.frame_id in by_frame and f.review_status != ReviewStatus.REJECTED
    ]


def train_student_step(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, label_set_id: int | None
) -> tuple[int, int | None]:
    """Train and register the student on ``D^l`` + ``D^p``; returns its model version id
    and the id of the student it warm-started from (None: from scratch)."""
    store = job_store(ctx)
    data, val = human_refs(view), validation_refs(view, store)
    pseudo = [] if label_set_id is None else pseudo_refs(ctx, view, store, label_set_id)
    if not data and not pseudo:
        raise JobFailedError("no labeled or pseudo-labeled frames to train the student on")
    net = NetworkConfig(
        num_classes=conf.classmap.num_classes, past=conf.student_past, future=conf.student_future
    )
    warm = _warm_start(ctx, store)
    warm_id = warm[0] if warm is not None else None
    extra = {
        "train_frames": len(data),
        "pseudo_frames": len(pseudo),
        "label_set_id": label_set_id,
        "warm_start_from": warm_id,
    }
    init = warm[1] if warm is not None else None
    mv = train_and_register(
        ctx,
        store,
        ModelRole.STUDENT,
        "student",
        net,
        data + pseudo,
        val,
        conf.classmap,
        extra,
        init,
    )
    return mv, warm_id


def evaluate_models(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, mv_ids: list[int]
) -> dict[str, Any]:
    """Official-style mIoU of each model version on the validation split, stored in its
    metrics as ``eval_miou``."""
    from models.metrics import SegmentationEvaluator

    store = job_store(ctx)
    val = [(seq, f) for seq, f in view.frames(Split.VALIDATION) if f.label_blob]
    if not val:
        raise JobFailedError("no validation frames with labels: set a validation split first")
    with ctx.session() as db:
        mvs = db.scalars(select(ModelVersion).where(ModelVersion.id.in_(mv_ids))).all()
        blobs = {int(m.id): str(m.checkpoint_blob) for m in mvs if m.checkpoint_blob}
    out: dict[str, Any] = {}
    total = len(val) * len(blobs)
    done = 0
    for mv_id, blob in blobs.items():
        net = predictor(store, blob, ctx.settings.device)
        ev = SegmentationEvaluator(conf.classmap.num_classes, conf.classmap.ignore)
        for seq, f in val:
            sequence = Sequence(seq.root)
            probs = net.predict_probs(sequence, sequence.frame_names.index(f.name))
            gt = conf.classmap.to_train(store.get_raw(str(f.label_blob), "<u4").astype(np.uint32))
            ev.add(probs.argmax(1), gt)
            done += 1
            ctx.progress("evaluate", done, total)
        res = ev.result(conf.classmap)
        out[str(mv_id)] = {"miou": res["miou"], "iou": res["iou"], "scans": res["scans"]}
        with ctx.session() as db:
            mv = db.get(ModelVersion, mv_id)
            if mv is not None:
                mv.metrics = {**mv.metrics, "eval_miou": res["miou"], "eval_job": ctx.job.id}
    return out


# ---------------------------------------------------------------------------- bodies
@with_view
def train_teachers(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Train one teacher per range of the project on ``D^l``; promote if better."""
    ids = train_teachers_step(ctx, conf, view)
    return {"teachers": ids, "promotion": {"teacher": _promote(ctx, ModelRole.TEACHER, ids)}}


@with_view
def pseudo_label(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Pseudo-label ``D^u`` of a sequence or the project with the promoted teachers."""
    return pseudo_label_project(ctx, conf, view, _teachers(ctx))


@with_view
def train_student(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Train the student on ``D^l`` and the latest pseudo-label set (``D^p``)."""
    mv, warm = train_student_step(ctx, conf, view, _latest_label_set(ctx))
    promotion = {"student": _promote(ctx, ModelRole.STUDENT, [mv])}
    return {"student": mv, "warm_start_from": warm, "promotion": promotion}


@with_view
def evaluate(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Evaluate one model version (param) or every promoted one on the validation split."""
    mv = ctx.job.params.get("model_version_id")
    if mv is None:
        with ctx.session() as db:
            q = select(ModelVersion.id).where(
                ModelVersion.project_id == ctx.job.project_id, ModelVersion.promoted.is_(True)
            )
            ids = [int(i) for i in db.scalars(q).all()]
    else:
        ids = [int(mv)]
    return {"models": evaluate_models(ctx, conf, view, ids)}


@with_view
def retrain(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """New teachers on ``D^l`` (accepted frames included), pseudo-labels from the promoted
    teachers, a student on ``D^l`` + ``D^p``; each role promoted only if it beats the
    current one on the frozen validation split."""
    teachers = train_teachers_step(ctx, conf, view)
    t_dec = _promote(ctx, ModelRole.TEACHER, teachers)
    labels = pseudo_label_project(ctx, conf, view, _teachers(ctx))
    student, warm = train_student_step(ctx, conf, view, int(labels["label_set_id"]))
    s_dec = _promote(ctx, ModelRole.STUDENT, [student])
    return {
        "trigger": ctx.job.params.get("trigger", "manual"),
        "teachers": teachers,
        "student": student,
        "warm_start_from": warm,
        "pseudo_labels": labels,
        "labeled_frames": len(human_refs(view)),
        "promotion": {"teacher": t_dec, "student": s_dec},
    }


def export(ctx: JobContext) -> dict[str, Any]:
    """The latest complete pseudo-label set as the exporter's zip (the HTTP zip with
    ``label_set_id`` of that set), stored as a blob."""
    store = job_store(ctx)
    ls_id = _latest_label_set(ctx)
    if ls_id is None:
        raise JobFailedError("no pseudo-label set to export")
    seq_filter = ctx.job.params.get("sequence_id")
    min_conf = float(ctx.job.params.get("min_confidence", 0.0))
    with ctx.session() as db:
        seqs = project_sequences(db, ctx.job.project_id)
        if seq_filter:
            seqs = [s for s in seqs if s.id == int(seq_filter)]
        plan = plan_export(db, seqs, ctx.job.project_id, None, ls_id, min_conf, True)
    total = len(plan.frames) + 2  # directory entries, the frames, the manifest

    def chunks() -> Any:
        for i, chunk in enumerate(stream_zip(store, plan)):
            ctx.progress("export", min(i + 1, total), total)
            yield chunk

    blob = store.put_chunks(chunks())
    sources = plan.sources()
    return {
        "blob": blob,
        "label_set_id": ls_id,
        "frames": len(plan.frames),
        "pseudo_frames": sources.get("pseudo", 0),
        "sources": sources,
    }


BODIES = {
    JobType.TRAIN_TEACHERS: train_teachers,
    JobType.PSEUDO_LABEL: pseudo_label,
    JobType.TRAIN_STUDENT: train_student,
    JobType.EVALUATE: evaluate,
    JobType.RETRAIN: retrain,
    JobType.EXPORT: export,
}
