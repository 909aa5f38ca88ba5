"""Job tasks. Each one loads inputs from the database and blob store, calls ``models/``,
stores results through :mod:`app.storage` / :mod:`app.db.labelsets`, and reports progress.

Idempotency (a job may run twice: reconciler, redelivery, retry): model versions are
upserted by ``(job, role, window)``, the label set of a job is found by its job id, label
set frames by ``(label set, frame)`` and review items by label set frame; blobs are
content-addressed. A re-run therefore leaves the same rows and files, and frames already
stored by an earlier attempt are skipped (a killed pseudo-label job resumes).
"""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import delete, select, update

from app.db.labelsets import (
    label_set_manifest,
    latest_complete_pseudo_set,
    write_label_set_frame,
)
from app.db.tables import (
    FrameRow,
    LabelSet,
    LabelSetFrame,
    ModelVersion,
    Project,
    ReviewItem,
    SequenceRow,
)
from app.retrain_policy import PromotionDecision, decide_promotion
from app.review_priority import PriorityWeights, class_frequencies, frame_priority, frame_stats
from app.storage import BlobStore
from models.checkpoint import Checkpoint, load_checkpoint
from models.class_balance import label_counts
from models.classmap import ClassMap
from models.concordance import apply_threshold, concordance
from models.dataset import FrameRef
from models.inference import Predictor, teacher_probs
from models.networks.config import NetworkConfig
from models.sequence import Sequence
from models.theta_choice import choose_theta
from models.training import TrainConfig, train
from worker.base import JobContext, JobFailedError, job_task
from worker.celery_app import celery_app
from worker.materialize import ProjectView, blob_path, materialize

# Loaded networks of this worker process, by checkpoint blob id: a model is loaded once
# and reused for every frame and every later job (checkpoints are immutable blobs).
_PREDICTORS: dict[str, Predictor] = {}
_MAX_CACHED = 16


# ---------------------------------------------------------------------------- helpers
@dataclass(frozen=True)
class ProjectConf:
    id: int
    classmap: ClassMap
    teacher_ranges: list[int]
    student_past: int
    student_future: int
    lam: float
    theta: float
    review: dict[str, Any]


def _project(ctx: JobContext) -> ProjectConf:
    with ctx.session() as db:
        p = db.get(Project, ctx.job.project_id)
        if p is None:
            raise JobFailedError(f"project {ctx.job.project_id} no longer exists")
        cm = ClassMap.from_yaml_text(p.class_map_yaml, name=p.class_map_name, path="project")
        return ProjectConf(
            p.id,
            cm,
            [int(r) for r in p.teacher_ranges],
            p.student_past,
            p.student_future,
            float(p.lambda_),
            float(p.theta),
            dict(p.review_settings or {}),
        )


def _store(ctx: JobContext) -> BlobStore:
    return BlobStore(ctx.settings.blob_dir)


def _work_dir(ctx: JobContext) -> Path:
    return ctx.settings.data_dir / "work" / f"job-{ctx.job.id}"


def _view(ctx: JobContext, sequence_ids: list[int] | None = None) -> ProjectView:
    with ctx.session() as db:
        return materialize(db, _store(ctx), ctx.job.project_id, _work_dir(ctx), sequence_ids)


def predictor(store: BlobStore, blob_id: str, device: str) -> Predictor:
    """The network of checkpoint ``blob_id``, loaded once per worker process."""
    hit = _PREDICTORS.get(blob_id)
    if hit is None:
        if len(_PREDICTORS) >= _MAX_CACHED:
            _PREDICTORS.pop(next(iter(_PREDICTORS)))
        hit = _PREDICTORS[blob_id] = Predictor.load(store.path(blob_id), device=device)
    return hit


def _human_refs(view: ProjectView) -> list[FrameRef]:
    """``D^l``: labeled frames (materialized with their ``labels/`` file)."""
    return [FrameRef(seq.root, f.index) for seq, f in view.frames("labeled") if f.label_blob]


def _val_refs(view: ProjectView, store: BlobStore) -> list[FrameRef]:
    """The frozen validation split, labels read straight from their blobs."""
    return [
        FrameRef(seq.root, f.index, labels=blob_path(store, f.label_blob))
        for seq, f in view.frames("validation")
        if f.label_blob
    ]


def _epochs(ctx: JobContext, n_frames: int, batch_size: int) -> int:
    """Epochs of a run on ``n_frames``: job param ``epochs``, else a step budget (job param
    or ``train_steps``) spread over ``ceil(n_frames / batch_size)`` steps per epoch, else
    ``train_epochs``."""
    if ctx.job.params.get("epochs"):
        return int(ctx.job.params["epochs"])
    steps = ctx.job.params.get("steps") or ctx.settings.train_steps
    if steps:
        per_epoch = max(1, -(-n_frames // batch_size))
        return max(1, round(int(steps) / per_epoch))
    return ctx.settings.train_epochs


def _train_one(
    ctx: JobContext,
    stage: str,
    net: NetworkConfig,
    data: list[FrameRef],
    val: list[FrameRef],
    classmap: ClassMap,
    init: Checkpoint | None = None,
) -> Checkpoint:
    batch = int(ctx.job.params.get("batch_size") or ctx.settings.train_batch_size)
    cfg = TrainConfig(
        network=net,
        epochs=_epochs(ctx, len(data), batch),
        batch_size=batch,
        lr=float(ctx.job.params.get("lr") or ctx.settings.train_lr),
        seed=int(ctx.job.params.get("seed", 0)),
        device=ctx.settings.device,
        class_weighting=ctx.job.params.get("class_weighting") or "none",
    )

    def progress(epoch: int, step: int, total: int, loss: float) -> None:
        ctx.progress(stage, step, total, epoch=epoch, loss=loss)

    return train(cfg, data, classmap, val=val or None, progress=progress, init=init)


def _register(
    ctx: JobContext, store: BlobStore, role: str, ckpt: Checkpoint, extra: dict[str, Any]
) -> int:
    """Upsert the model version of this job, role and window; returns its id."""
    blob = store.put_bytes(ckpt.to_bytes())
    keep = ("val_miou", "val_iou", "loss", "temperature", "class_weights")
    metrics = {k: v for k, v in ckpt.metrics.items() if k in keep}
    metrics.update(extra)
    with ctx.session() as db:
        mv = db.scalar(
            select(ModelVersion).where(
                ModelVersion.job_id == ctx.job.id,
                ModelVersion.role == role,
                ModelVersion.window_past == ckpt.network.past,
                ModelVersion.window_future == ckpt.network.future,
            )
        )
        if mv is None:
            mv = ModelVersion(
                project_id=ctx.job.project_id,
                job_id=ctx.job.id,
                role=role,
                window_past=ckpt.network.past,
                window_future=ckpt.network.future,
            )
            db.add(mv)
        mv.config = ckpt.network.model_dump(mode="json")
        mv.metrics = metrics
        mv.checkpoint_blob = blob
        db.flush()
        return int(mv.id)


def _mean_val(mvs: list[ModelVersion]) -> float | None:
    vals = [m.metrics.get("val_miou") for m in mvs]
    if not vals or any(v is None for v in vals):
        return None
    return float(np.mean([float(v) for v in vals if v is not None]))


def _promote(ctx: JobContext, role: str, candidate_ids: list[int]) -> dict[str, Any]:
    """Promote ``candidate_ids`` (one role) if they beat the promoted ones on validation.

    Teachers are compared as a group (mean validation mIoU). The decision and both numbers
    are stored in the job result (by the caller) and in each candidate's metrics.
    """
    with ctx.session() as db:
        db.execute(select(Project.id).where(Project.id == ctx.job.project_id).with_for_update())
        cands = db.scalars(select(ModelVersion).where(ModelVersion.id.in_(candidate_ids))).all()
        current = db.scalars(
            select(ModelVersion).where(
                ModelVersion.project_id == ctx.job.project_id,
                ModelVersion.role == role,
                ModelVersion.promoted.is_(True),
                ModelVersion.id.not_in(candidate_ids),
            )
        ).all()
        cand, inc = _mean_val(list(cands)), _mean_val(list(current))
        if not current:
            decision = decide_promotion(cand if cand is not None else 0.0, None)
        elif cand is None or inc is None:  # nothing to compare on: keep the promoted one
            decision = PromotionDecision(False, cand or 0.0, inc, "no validation mIoU to compare")
        else:
            decision = decide_promotion(cand, inc, ctx.settings.promotion_min_gain)
        record = {**decision.as_dict(), "role": role, "candidates": candidate_ids}
        record["incumbents"] = [m.id for m in current]
        if decision.promote:
            for m in current:
                m.promoted = False
        for m in cands:
            m.promoted = decision.promote or m.promoted
            m.metrics = {**m.metrics, "promotion": record}
        ctx.log.info("promotion %s: %s", role, decision.reason)
        return record


def _promoted_teachers(ctx: JobContext) -> list[ModelVersion]:
    with ctx.session() as db:
        q = select(ModelVersion).where(
            ModelVersion.project_id == ctx.job.project_id,
            ModelVersion.role == "teacher",
            ModelVersion.checkpoint_blob.is_not(None),
        )
        teachers = list(db.scalars(q.where(ModelVersion.promoted.is_(True))).all())
        return sorted(teachers, key=lambda m: (m.window_past, m.window_future))


def _train_teachers(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> list[int]:
    store = _store(ctx)
    data, val = _human_refs(view), _val_refs(view, store)
    if not data:
        raise JobFailedError("no labeled frames (D^l is empty): mark frames labeled first")
    ids = []
    for n in conf.teacher_ranges:
        net = NetworkConfig(num_classes=conf.classmap.num_classes, past=n, future=n)
        ckpt = _train_one(ctx, f"teacher -{n}:{n}", net, data, val, conf.classmap)
        ids.append(_register(ctx, store, "teacher", ckpt, {"train_frames": len(data)}))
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
                ModelVersion.role == "student",
                ModelVersion.promoted.is_(True),
                ModelVersion.checkpoint_blob.is_not(None),
            )
            .order_by(ModelVersion.id.desc())
            .limit(1)
        ).first()
    if row is None:
        return None
    return int(row[0]), load_checkpoint(store.path(str(row[1])))


def _train_student(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, label_set_id: int | None
) -> tuple[int, int | None]:
    """Train and register the student; returns its model version id and the id of the
    student it warm-started from (None: from scratch)."""
    store = _store(ctx)
    data, val = _human_refs(view), _val_refs(view, store)
    pseudo: list[FrameRef] = []
    if label_set_id is not None:
        with ctx.session() as db:
            rows = db.execute(
                select(
                    LabelSetFrame.frame_id, LabelSetFrame.label_blob, LabelSetFrame.confidence_blob
                ).where(LabelSetFrame.label_set_id == label_set_id)
            ).all()
        by_frame = {int(r[0]): (r[1], r[2]) for r in rows}
        # D^p: pseudo-labeled frames still in D^u and not rejected, weighted by confidence.
        for seq, f in view.frames("unlabeled"):
            if f.frame_id in by_frame and f.review_status != "rejected":
                lab, conf_blob = by_frame[f.frame_id]
                pseudo.append(
                    FrameRef(seq.root, f.index, blob_path(store, lab), blob_path(store, conf_blob))
                )
    if not data and not pseudo:
        raise JobFailedError("no labeled or pseudo-labeled frames to train the student on")
    net = NetworkConfig(
        num_classes=conf.classmap.num_classes, past=conf.student_past, future=conf.student_future
    )
    warm = _warm_start(ctx, store)
    init = warm[1] if warm is not None else None
    ckpt = _train_one(ctx, "student", net, data + pseudo, val, conf.classmap, init)
    warm_id = warm[0] if warm is not None else None
    extra = {
        "train_frames": len(data),
        "pseudo_frames": len(pseudo),
        "label_set_id": label_set_id,
        "warm_start_from": warm_id,
    }
    return _register(ctx, store, "student", ckpt, extra), warm_id


def _labeled_class_freq(
    ctx: JobContext, conf: ProjectConf, view: ProjectView
) -> npt.NDArray[np.float64]:
    store = _store(ctx)
    labels = (
        conf.classmap.to_train(store.get_raw(f.label_blob, "<u4").astype(np.uint32))
        for _seq, f in view.frames("labeled")
        if f.label_blob
    )
    counts = label_counts(labels, conf.classmap.num_classes)
    counts[0] = 0  # the ignore class is never "rare"
    return class_frequencies(counts)


def _label_set_for_job(
    ctx: JobContext,
    teachers: list[ModelVersion],
    conf: ProjectConf,
    theta: float,
    theta_choice: dict[str, Any] | None,
) -> int:
    with ctx.session() as db:
        ls = db.scalar(select(LabelSet).where(LabelSet.job_id == ctx.job.id))
        if ls is None:
            ls = LabelSet(
                project_id=ctx.job.project_id,
                kind="pseudo",
                job_id=ctx.job.id,
                model_version_id=teachers[0].id,
                params={
                    "lambda": conf.lam,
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


def _job_theta(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, store: BlobStore, nets: list[Predictor]
) -> tuple[float, dict[str, Any] | None]:
    """The project's theta, or with job param ``target_precision`` the lowest theta whose
    pseudo-labels on the frozen validation split reach that precision (and its record)."""
    target = ctx.job.params.get("target_precision")
    if target is None:
        return conf.theta, None
    val = _val_refs(view, store)
    if not val:
        raise JobFailedError("target_precision needs labeled validation frames (none are set)")
    choice = choose_theta(nets, val, float(target), lam=conf.lam)
    ctx.log.info("theta %s chosen for precision %s on %d frames", choice.theta, target, len(val))
    return choice.theta, choice.describe()


def _pseudo_label(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, teachers: list[ModelVersion]
) -> dict[str, Any]:
    """Pseudo-label every ``D^u`` frame of ``view`` with ``teachers``; returns a summary."""
    if not teachers:
        raise JobFailedError("no promoted teachers: run train_teachers (or retrain) first")
    store = _store(ctx)
    nets = [predictor(store, str(t.checkpoint_blob), ctx.settings.device) for t in teachers]
    past, future = max(n.past for n in nets), max(n.future for n in nets)
    theta, theta_choice = _job_theta(ctx, conf, view, store, nets)
    label_set_id = _label_set_for_job(ctx, teachers, conf, theta, theta_choice)
    freq = _labeled_class_freq(ctx, conf, view)
    rare = float(conf.review.get("rare_class_freq", ctx.settings.review_rare_class_freq))
    weights = PriorityWeights(
        **{
            k: float(conf.review[k])
            for k in ("confidence", "disagreement", "rare", "coverage")
            if k in conf.review
        }
    )
    todo = list(view.frames("unlabeled"))
    with ctx.session() as db:
        done_ids = set(
            db.scalars(
                select(LabelSetFrame.frame_id).where(LabelSetFrame.label_set_id == label_set_id)
            ).all()
        )
    points = kept = 0
    for i, (seq, f) in enumerate(todo):
        ctx.progress("pseudo_label", i, len(todo))
        if f.frame_id in done_ids:  # stored by an earlier attempt of this job
            continue
        sequence = Sequence(seq.root)
        window = sequence.window(sequence.frame_names.index(f.name), past, future)
        # one voxel subsampling and neighbour search shared by the teachers (the CPU cost)
        probs = np.stack(teacher_probs(nets, window))  # (T, P, K)
        pl = concordance(probs, lam=conf.lam, theta=None)
        thr = apply_threshold(pl, theta, num_classes=probs.shape[2])
        raw = np.where(thr.label == 0, 0, conf.classmap.to_raw(thr.label)).astype(np.uint32)
        stats = frame_stats(pl.label, pl.confidence, pl.votes, len(nets), theta, freq, rare)
        with ctx.session() as db:
            # votes: (P,) uint8 agreement counts, the same file `concord pseudo-label` writes.
            lsf = write_label_set_frame(
                db,
                store,
                label_set_id,
                f.frame_id,
                raw,
                pl.confidence,
                pl.votes,
                theta,
                n_teachers=len(nets),
            )
            # One open review item per frame: drop unclaimed items of older label sets.
            db.execute(
                delete(ReviewItem).where(
                    ReviewItem.frame_id == f.frame_id,
                    ReviewItem.status == "open",
                    ReviewItem.label_set_frame_id != lsf.id,
                )
            )
            item = db.scalar(select(ReviewItem).where(ReviewItem.label_set_frame_id == lsf.id))
            if item is None:
                item = ReviewItem(
                    project_id=ctx.job.project_id, frame_id=f.frame_id, label_set_frame_id=lsf.id
                )
                db.add(item)
            item.priority = frame_priority(stats, weights)
            item.stats = {**stats.as_dict(), "teachers": len(nets)}
            db.execute(
                update(FrameRow).where(FrameRow.id == f.frame_id).values(review_status="pending")
            )
        points += len(raw)
        kept += int((raw != 0).sum())
    ctx.progress("pseudo_label", len(todo), len(todo))
    return {
        "label_set_id": label_set_id,
        "frames": len(todo),
        "teachers": [t.id for t in teachers],
        "coverage_new_frames": kept / points if points else None,
        "theta": theta,
        "theta_choice": theta_choice,
    }


def _evaluate(
    ctx: JobContext, conf: ProjectConf, view: ProjectView, mv_ids: list[int]
) -> dict[str, Any]:
    from models.metrics import SegmentationEvaluator

    store = _store(ctx)
    val = [(seq, f) for seq, f in view.frames("validation") if f.label_blob]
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


def _cleanup(ctx: JobContext) -> None:
    shutil.rmtree(_work_dir(ctx), ignore_errors=True)


def _with_view(
    fn: Callable[[JobContext, ProjectConf, ProjectView], dict[str, Any]],
) -> Callable[[JobContext], dict[str, Any]]:
    def body(ctx: JobContext) -> dict[str, Any]:
        conf = _project(ctx)
        seq = ctx.job.params.get("sequence_id")
        try:
            return fn(ctx, conf, _view(ctx, [int(seq)] if seq else None))
        finally:
            _cleanup(ctx)

    return body


# ---------------------------------------------------------------------------- tasks
@job_task(celery_app, "concord.train_teachers")
@_with_view
def train_teachers(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Train one teacher per range of the project on ``D^l``; promote if better."""
    ids = _train_teachers(ctx, conf, view)
    return {"teachers": ids, "promotion": {"teacher": _promote(ctx, "teacher", ids)}}


@job_task(celery_app, "concord.pseudo_label")
@_with_view
def pseudo_label(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Pseudo-label ``D^u`` of a sequence or the project with the promoted teachers."""
    return _pseudo_label(ctx, conf, view, _promoted_teachers(ctx))


def _latest_label_set(ctx: JobContext) -> int | None:
    """The newest pseudo label set whose job succeeded: a cancelled, failed or still running
    pseudo_label job's set holds only some frames and must not train a student or export."""
    with ctx.session() as db:
        return latest_complete_pseudo_set(db, ctx.job.project_id)


@job_task(celery_app, "concord.train_student")
@_with_view
def train_student(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Train the student on ``D^l`` and the latest pseudo-label set (``D^p``)."""
    mv, warm = _train_student(ctx, conf, view, _latest_label_set(ctx))
    promotion = {"student": _promote(ctx, "student", [mv])}
    return {"student": mv, "warm_start_from": warm, "promotion": promotion}


@job_task(celery_app, "concord.evaluate")
@_with_view
def evaluate(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """Evaluate one model version (param) or every promoted one on the validation split."""
    mv = ctx.job.params.get("model_version_id")
    if mv is None:
        with ctx.session() as db:
            ids = [
                int(i)
                for i in db.scalars(
                    select(ModelVersion.id).where(
                        ModelVersion.project_id == ctx.job.project_id,
                        ModelVersion.promoted.is_(True),
                    )
                ).all()
            ]
    else:
        ids = [int(mv)]
    return {"models": _evaluate(ctx, conf, view, ids)}


@job_task(celery_app, "concord.retrain")
@_with_view
def retrain(ctx: JobContext, conf: ProjectConf, view: ProjectView) -> dict[str, Any]:
    """New teachers on ``D^l`` (accepted frames included), pseudo-labels from the promoted
    teachers, a student on ``D^l`` + ``D^p``; each role promoted only if it beats the
    current one on the frozen validation split."""
    teachers = _train_teachers(ctx, conf, view)
    t_dec = _promote(ctx, "teacher", teachers)
    labels = _pseudo_label(ctx, conf, view, _promoted_teachers(ctx))
    student, warm = _train_student(ctx, conf, view, int(labels["label_set_id"]))
    s_dec = _promote(ctx, "student", [student])
    return {
        "trigger": ctx.job.params.get("trigger", "manual"),
        "teachers": teachers,
        "student": student,
        "warm_start_from": warm,
        "pseudo_labels": labels,
        "labeled_frames": len(_human_refs(view)),
        "promotion": {"teacher": t_dec, "student": s_dec},
    }


@job_task(celery_app, "concord.export")
def export(ctx: JobContext) -> dict[str, Any]:
    """Zip the latest pseudo-label set (SemanticKITTI ``predictions/`` layout) into a blob."""
    store = _store(ctx)
    ls_id = _latest_label_set(ctx)
    if ls_id is None:
        raise JobFailedError("no pseudo-label set to export")
    seq_filter = ctx.job.params.get("sequence_id")
    min_conf = float(ctx.job.params.get("min_confidence", 0.0))
    with ctx.session() as db:
        q = (
            select(LabelSetFrame, FrameRow.name, SequenceRow.id)
            .join(FrameRow, LabelSetFrame.frame_id == FrameRow.id)
            .join(SequenceRow, FrameRow.sequence_id == SequenceRow.id)
            .where(LabelSetFrame.label_set_id == ls_id)
            .order_by(SequenceRow.id, FrameRow.index)
        )
        if seq_filter:
            q = q.where(SequenceRow.id == int(seq_filter))
        rows = db.execute(q).all()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for i, (lsf, name, seq_id) in enumerate(rows):
            base = f"sequences/{seq_id:02d}"
            lab = store.get_raw(lsf.label_blob, "<u4").astype(np.uint32)
            if min_conf > 0 and lsf.confidence_blob:
                lab = np.where(store.get_array(lsf.confidence_blob) >= min_conf, lab, 0)
            zf.writestr(f"{base}/predictions/{name}.label", lab.astype("<u4").tobytes())
            if lsf.confidence_blob:
                zf.writestr(f"{base}/confidence/{name}.npy", store.get_bytes(lsf.confidence_blob))
            if lsf.votes_blob:  # (N,) uint8 agreement counts, as `concord pseudo-label` writes
                zf.writestr(f"{base}/votes/{name}.npy", store.get_bytes(lsf.votes_blob))
            ctx.progress("export", i + 1, len(rows))
        with ctx.session() as db:
            ls = db.get(LabelSet, ls_id)
            label_sets = [] if ls is None else [label_set_manifest(ls)]
        manifest = {
            "label_set_id": ls_id,
            "frames": len(rows),
            "min_confidence": min_conf,
            "label_sets": label_sets,
        }
        zf.writestr("manifest.json", json.dumps(manifest, indent=2))
    blob = store.put_bytes(buf.getvalue())
    return {"blob": blob, "label_set_id": ls_id, "frames": len(rows)}
