"""Training a model and registering it: the one path of the CLI and the worker.

:func:`fit` trains (or resumes, or keeps) one network; :func:`train_and_register` is the
worker's teacher or student run: a config from the job's params and the settings, the
training, and the model version row. The steps-to-epochs rule is
``models.training.planned_epochs`` (``TrainConfig.steps``), shared with the bench.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.tables import ModelVersion
from app.enums import ModelRole, Split
from app.loop.jobs import JobContext
from app.loop.materialize import ProjectView, blob_path
from app.settings import Settings
from app.storage import BlobStore
from models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from models.classmap import ClassMap
from models.dataset import FrameRef
from models.networks.config import NetworkConfig
from models.training import Progress, TrainConfig, planned_epochs, train

# Checkpoint metrics copied into the model version row (the loss curve stays in the blob).
REGISTERED_METRICS = ("val_miou", "val_iou", "loss", "temperature", "class_weights")


@dataclass(frozen=True)
class Fitted:
    checkpoint: Checkpoint
    kept: bool  # True: ``out`` already held this run, finished; nothing was trained


def fit(
    cfg: TrainConfig,
    data: list[FrameRef],
    classmap: ClassMap,
    *,
    val: list[FrameRef] | None = None,
    progress: Progress | None = None,
    init: Checkpoint | None = None,
    out: Path | None = None,
    split: dict[str, Any] | None = None,
) -> Fitted:
    """Train ``cfg`` on ``data``; with ``out``, resume an unfinished checkpoint of the same
    network found there (or keep a finished one that has its validation mIoU), save after
    every epoch and at the end. ``init``: warm-start weights (ignored when resuming)."""
    resume = None
    if out is not None and out.is_file():
        old = load_checkpoint(out)
        epochs = planned_epochs(cfg, data)
        if old.network == cfg.network and old.epoch < epochs:
            resume = old
        elif old.network == cfg.network and old.epoch >= epochs and "val_miou" in old.metrics:
            return Fitted(old, kept=True)
    ckpt = train(
        cfg,
        data,
        classmap,
        val=val or None,
        split=split,
        progress=progress,
        resume=resume,
        checkpoint_path=out,
        init=init if resume is None else None,
    )
    if out is not None:
        save_checkpoint(out, ckpt)
    return Fitted(ckpt, kept=False)


def job_train_config(params: dict[str, Any], settings: Settings, net: NetworkConfig) -> TrainConfig:
    """A worker training's config: job params (``epochs``, ``steps``, ``batch_size``,
    ``lr``, ``seed``, ``class_weighting``) over the settings' ``train_*`` defaults. An
    explicit ``epochs`` wins over any step budget; else ``steps`` (param or
    ``CONCORD_TRAIN_STEPS``) decides the epochs."""
    epochs = params.get("epochs")
    steps = None if epochs else (params.get("steps") or settings.train_steps)
    return TrainConfig(
        network=net,
        epochs=int(epochs or settings.train_epochs),
        steps=int(steps) if steps else None,
        batch_size=int(params.get("batch_size") or settings.train_batch_size),
        lr=float(params.get("lr") or settings.train_lr),
        seed=int(params.get("seed", 0)),
        device=settings.device,
        class_weighting=params.get("class_weighting") or "none",
    )


def register_model(
    db: Session,
    store: BlobStore,
    project_id: int,
    job_id: int,
    role: str,
    ckpt: Checkpoint,
    extra: dict[str, Any],
) -> int:
    """Upsert the model version of this job, role and window (a re-run leaves one row);
    returns its id."""
    blob = store.put_bytes(ckpt.to_bytes())
    metrics = {k: v for k, v in ckpt.metrics.items() if k in REGISTERED_METRICS}
    metrics.update(extra)
    mv = db.scalar(
        select(ModelVersion).where(
            ModelVersion.job_id == job_id,
            ModelVersion.role == role,
            ModelVersion.window_past == ckpt.network.past,
            ModelVersion.window_future == ckpt.network.future,
        )
    )
    if mv is None:
        mv = ModelVersion(
            project_id=project_id,
            job_id=job_id,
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


def human_refs(view: ProjectView) -> list[FrameRef]:
    """``D^l``: labeled frames (materialized with their ``labels/`` file)."""
    return [FrameRef(seq.root, f.index) for seq, f in view.frames(Split.LABELED) if f.label_blob]


def validation_refs(view: ProjectView, store: BlobStore) -> list[FrameRef]:
    """The frozen validation split, labels read straight from their blobs."""
    return [
        FrameRef(seq.root, f.index, labels=blob_path(store, f.label_blob))
        for seq, f in view.frames(Split.VALIDATION)
        if f.label_blob
    ]


def train_and_register(
    ctx: JobContext,
    store: BlobStore,
    role: ModelRole,
    stage: str,
    net: NetworkConfig,
    data: list[FrameRef],
    val: list[FrameRef],
    classmap: ClassMap,
    extra: dict[str, Any],
    init: Checkpoint | None = None,
) -> int:
    """Train one model of the job (progress under ``stage``) and register it; its id."""
    cfg = job_train_config(ctx.job.params, ctx.settings, net)

    def report(epoch: int, step: int, total: int, loss: float) -> None:
        ctx.progress(stage, step, total, epoch=epoch, loss=loss)

    ckpt = fit(cfg, data, classmap, val=val, progress=report, init=init).checkpoint
    with ctx.session() as db:
        return register_model(db, store, ctx.job.project_id, ctx.job.id, role, ckpt, extra)
