"""What each job type does, as a body ``(ctx) -> result dict`` over the domain steps; the
worker registers one Celery task per body (``worker/tasks.py``).

Idempotency (a job or a chunk may run twice: reconciler, redelivery, retry): model
versions are upserted by ``(job, role, window)``, the label set of a job is found by its
job id, label set frames by ``(label set, frame)`` and review items by label set frame;
blobs are content-addressed. A re-run therefore leaves the same rows and files; a killed
fanned-out job loses at most the chunks its worker held, which the reconciler re-sends.

Fanned out over the inference workers (:data:`CHUNK_KINDS`, :mod:`app.loop.chunks`):
``pseudo_label``, ``evaluate`` and ``export``; each has a parent body that plans, a chunk
body over some frames and a finaliser that runs once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
from collections.abc import Iterator
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.labelsets import latest_complete_pseudo_set
from app.db.session import session_scope
from app.db.tables import FrameRow, LabelSetFrame, ModelVersion
from app.enums import JobType, ModelRole, ReviewStatus, Split
from app.loop.chunks import ChunkContext, ChunkKind, chunk_plans, fan_out, job_plan
from app.loop.export import (
    ExportFrame,
    ExportPlan,
    assemble_zip,
    encode_part,
    plan_export,
    project_sequences,
)
from app.loop.jobs import JobContext, JobFailedError, JobInfo
from app.loop.materialize import FrameInfo, ProjectView, SequenceView, blob_path, materialize
from app.loop.project import ProjectConf, job_store, project_conf, with_view, work_dir
from app.loop.pseudo_label import (
    finish_labeling,
    label_frames,
    labeling_plan,
    plan_label_set,
    predictor,
    promoted_teachers,
    pseudo_label_project,
)
from app.loop.retrain import promote
from app.loop.training import human_refs, train_and_register, validation_refs
from app.settings import Settings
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


@contextlib.contextmanager
def chunk_frames(ctx: ChunkContext) -> Iterator[list[tuple[SequenceView, FrameInfo]]]:
    """The chunk's frames (those still in the project), in a view of their sequences only
    (``job-<id>-chunk-<i>`` in the work folder, removed afterwards), by sequence and index."""
    wanted = set(ctx.chunk.frame_ids)
    with ctx.session() as db:
        seqs = db.scalars(select(FrameRow.sequence_id).where(FrameRow.id.in_(wanted))).all()
    work = work_dir(ctx).with_name(f"job-{ctx.job.id}-chunk-{ctx.chunk.index}")
    try:
        with ctx.session() as db:
            view = materialize(db, job_store(ctx), ctx.job.project_id, work, sorted(set(seqs)))
        yield [(s, f) for s, f in view.frames() if f.frame_id in wanted]
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ---------------------------------------------------------------------------- bodies
@with_view
def train_teachers(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Train one teacher per range of the project on ``D^l``; promote if better."""
    ids = train_teachers_step(ctx, conf, view)
    return {"teachers": ids, "promotion": {"teacher": _promote(ctx, ModelRole.TEACHER, ids)}}


@with_view
def pseudo_label(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Pseudo-label ``D^u`` of a sequence or the project with the promoted teachers: plan
    the label set here, then fan the frames out in chunks (:func:`pseudo_label_chunk` on
    any inference worker, :func:`finish_pseudo_label` once at the end)."""
    plan = plan_label_set(ctx, conf, view, _teachers(ctx))
    frames = [f.frame_id for _seq, f in view.frames(Split.UNLABELED)]
    if not frames:
        with ctx.session() as db:
            return finish_labeling(db, ctx.job.project_id, conf, plan, [])
    fan_out(ctx, frames)


def pseudo_label_chunk(ctx: ChunkContext) -> dict[str, Any]:
    """One chunk of a pseudo-label job: its frames, labeled with the job's plan, over a view
    of their sequences; the records :func:`finish_pseudo_label` opens review items from.
    A frame that left ``D^u`` since the plan (a reviewer labeled it) is skipped."""
    with ctx.session() as db:
        conf = project_conf(db, ctx.job.project_id)
        plan = labeling_plan(db, ctx.job.id)
    with chunk_frames(ctx) as frames:
        todo = [(s, f) for s, f in frames if f.split == Split.UNLABELED]
        return {"frames": label_frames(ctx, conf, plan, todo)}


def finish_pseudo_label(
    db: Session, job: JobInfo, chunks: list[dict[str, Any]], _settings: Settings,
    _prepared: dict[str, Any],
) -> dict[str, Any]:  # fmt: skip
    """The finaliser: open the review items of every chunk's frames; the job's result."""
    conf = project_conf(db, job.project_id)
    frames = [fr for c in chunks for fr in c.get("frames", [])]
    return finish_labeling(db, job.project_id, conf, labeling_plan(db, job.id), frames)


@with_view
def train_student(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Train the student on ``D^l`` and the latest pseudo-label set (``D^p``)."""
    mv, warm = train_student_step(ctx, conf, view, _latest_label_set(ctx))
    promotion = {"student": _promote(ctx, ModelRole.STUDENT, [mv])}
    return {"student": mv, "warm_start_from": warm, "promotion": promotion}


@with_view
def evaluate(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Evaluate one model version (param) or every promoted one on the validation split:
    the plan (each model's checkpoint, each frame's ground-truth blob) is fixed here, the
    frames go out in chunks (:func:`evaluate_chunk`: per-frame confusion counts on any
    inference worker) and :func:`finish_evaluate` sums them into the metrics once."""
    mv = ctx.job.params.get("model_version_id")
    with ctx.session() as db:
        q = select(ModelVersion.id, ModelVersion.checkpoint_blob).where(
            ModelVersion.project_id == ctx.job.project_id,
            ModelVersion.checkpoint_blob.is_not(None),
        )
        if mv is None:
            q = q.where(ModelVersion.promoted.is_(True))
        else:
            q = q.where(ModelVersion.id == int(mv))
        models = {str(i): str(b) for i, b in db.execute(q.order_by(ModelVersion.id)).all()}
    val = [f for _seq, f in view.frames(Split.VALIDATION) if f.label_blob]
    if not val:
        raise JobFailedError("no validation frames with labels: set a validation split first")
    if not models:
        return {"models": {}}
    labels = {f.frame_id: f.label_blob for f in val}
    fan_out(
        ctx,
        [f.frame_id for f in val],
        plan={"models": models},
        chunk_plan=lambda ids: {"labels": {str(i): labels[i] for i in ids}},
    )


def evaluate_chunk(ctx: ChunkContext) -> dict[str, Any]:
    """One chunk of an evaluate job: per model, the ``(K, K)`` confusion counts (training
    ids) of the chunk's frames against the ground truth the plan fixed, with its point and
    scan counts. Integer counts: the finaliser's sum over chunks is exactly the count over
    all frames at once, whatever the chunking. Models come from this process's cache."""
    from models.metrics import SegmentationEvaluator

    store = job_store(ctx)
    models, labels = ctx.plan()["models"], ctx.chunk.plan["labels"]
    with ctx.session() as db:
        conf = project_conf(db, ctx.job.project_id)
    cm = conf.classmap
    nets = {mv: predictor(store, blob, ctx.settings.device) for mv, blob in models.items()}
    evs = {mv: SegmentationEvaluator(cm.num_classes, cm.ignore) for mv in nets}
    points = scans = 0
    with chunk_frames(ctx) as frames:
        for i, (seq, f) in enumerate(frames):
            ctx.progress("evaluate", i, len(frames))
            sequence = Sequence(seq.root)
            index = sequence.frame_names.index(f.name)
            raw = store.get_raw(str(labels[str(f.frame_id)]), "<u4").astype(np.uint32)
            gt = cm.to_train(raw)
            for mv, net in nets.items():
                evs[mv].add(net.predict_probs(sequence, index).argmax(1), gt)
            points += int(gt.size)
            scans += 1
        ctx.progress("evaluate", len(frames), len(frames))
    return {
        "models": {mv: ev.conf.tolist() for mv, ev in evs.items()},
        "points": points,
        "scans": scans,
    }


def finish_evaluate(
    db: Session, job: JobInfo, chunks: list[dict[str, Any]], _settings: Settings,
    _prepared: dict[str, Any],
) -> dict[str, Any]:  # fmt: skip
    """The finaliser: sum the chunks' confusion counts per model into the official-style
    mIoU (``models.metrics.SegmentationEvaluator``), stored in each model version's
    metrics as ``eval_miou``; the job's result."""
    from models.metrics import SegmentationEvaluator

    conf = project_conf(db, job.project_id)
    out: dict[str, Any] = {}
    for mv in job_plan(db, job.id)["models"]:
        ev = SegmentationEvaluator(conf.classmap.num_classes, conf.classmap.ignore)
        for c in chunks:
            ev.add_counts(c["models"][mv], c["points"], c["scans"])
        res = ev.result(conf.classmap)
        out[mv] = {"miou": res["miou"], "iou": res["iou"], "scans": res["scans"]}
        row = db.get(ModelVersion, int(mv))
        if row is not None:
            row.metrics = {**row.metrics, "eval_miou": res["miou"], "eval_job": job.id}
    return {"models": out}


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
    ``label_set_id`` of that set), stored as a blob. The plan (every frame's entry, the
    manifest, the compression) is fixed here; chunks (:func:`export_chunk`, any inference
    worker) write their frames' members and :func:`finish_export` splices them once."""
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
    stored = {
        "label_set_id": ls_id,
        "compression": ctx.settings.export_compression,
        "min_confidence": plan.min_confidence,
        "manifest": plan.manifest,
    }
    if not plan.frames:
        blob = store.put_chunks(assemble_zip(store, plan, [], ctx.settings.export_compression))
        return _export_result(blob, ls_id, plan)
    entries = {e.frame_id: dataclasses.asdict(e) for e in plan.frames}
    fan_out(
        ctx,
        [e.frame_id for e in plan.frames],
        plan=stored,
        chunk_plan=lambda ids: {"frames": [entries[i] for i in ids]},
    )


def _export_plan(stored: dict[str, Any], parts: list[dict[str, Any]]) -> ExportPlan:
    """The export plan from the job's plan and its chunks' frame entries (in order)."""
    frames = [ExportFrame(**e) for p in parts for e in p.get("frames", [])]
    return ExportPlan(frames, dict(stored["manifest"]), float(stored["min_confidence"]))


def _export_result(blob: str, ls_id: int, plan: ExportPlan) -> dict[str, Any]:
    sources = plan.sources()
    return {
        "blob": blob,
        "label_set_id": ls_id,
        "frames": len(plan.frames),
        "pseudo_frames": sources.get("pseudo", 0),
        "sources": sources,
    }


def export_chunk(ctx: ChunkContext) -> dict[str, Any]:
    """One chunk of an export job: the archive members of its frames as one part blob
    (``app.loop.export.encode_part``); a re-run writes the same blob."""
    store = job_store(ctx)
    stored = ctx.plan()
    plan = _export_plan(stored, [ctx.chunk.plan])
    frames = plan.frames
    tag = {"job": ctx.job.id, "chunk": ctx.chunk.index}

    def progress(done: int) -> None:
        ctx.progress("export", done, len(frames))

    part = encode_part(
        store, frames, plan.min_confidence, str(stored["compression"]), tag, progress
    )
    return {"part": store.put_chunks(part)}


def splice_export(settings: Settings, job: JobInfo, chunks: list[dict[str, Any]]) -> dict[str, Any]:
    """Before the finaliser, with no row locked: splice the chunks' parts into the archive
    blob (the long part); the job's result, naming it."""
    store = BlobStore(settings.blob_dir)
    with session_scope(settings.database_url) as db:
        stored = job_plan(db, job.id)
        plan = _export_plan(stored, chunk_plans(db, job.id))
    parts = [str(c["part"]) for c in chunks]
    blob = store.put_chunks(assemble_zip(store, plan, parts, str(stored["compression"])))
    return _export_result(blob, int(stored["label_set_id"]), plan)


def finish_export(
    _db: Session, _job: JobInfo, _chunks: list[dict[str, Any]], _settings: Settings,
    spliced: dict[str, Any],
) -> dict[str, Any]:  # fmt: skip
    """The finaliser: the result :func:`splice_export` made (the plan is fixed, so it holds
    at commit time too)."""
    return spliced


def drop_export_parts(settings: Settings, chunks: list[dict[str, Any]]) -> None:
    """After the archive committed: its parts are scratch (each names its job and chunk,
    so no other job's archive needs them)."""
    store = BlobStore(settings.blob_dir)
    for c in chunks:
        store.delete(str(c["part"]))


# Fanned-out job types: the body of one chunk, the finaliser of the job, the clean-up.
CHUNK_KINDS: dict[JobType, ChunkKind] = {
    JobType.PSEUDO_LABEL: ChunkKind(pseudo_label_chunk, finish_pseudo_label),
    JobType.EVALUATE: ChunkKind(evaluate_chunk, finish_evaluate),
    JobType.EXPORT: ChunkKind(export_chunk, finish_export, drop_export_parts, splice_export),
}

BODIES = {
    JobType.TRAIN_TEACHERS: train_teachers,
    JobType.PSEUDO_LABEL: pseudo_label,
    JobType.TRAIN_STUDENT: train_student,
    JobType.EVALUATE: evaluate,
    JobType.RETRAIN: retrain,
    JobType.EXPORT: export,
}
