"""Training loop for teachers and students (one function, the window decides which).

``train(config, data, classmap, ...) -> Checkpoint``: Adam, cosine learning-rate decay,
augmentation, deterministic order and seeds, confidence-weighted student loss
(``models.losses.student_loss``: c = 1 for human labels, c from the ``.npy`` for
pseudo-labels, ignore excluded), progress callback, resumable checkpoints.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from models.calibration import fit_temperature
from models.calibration import nll as calibration_nll
from models.checkpoint import Checkpoint, save_checkpoint
from models.class_balance import ClassWeighting, class_weights
from models.classmap import ClassMap
from models.dataset import AugmentConfig, FrameRef, WindowDataset, augment, collate
from models.inference import logits_of
from models.losses import student_loss
from models.metrics import SegmentationEvaluator
from models.networks.config import NetworkConfig
from models.networks.device import resolve_device
from models.networks.registry import build_network
from models.splits import class_counts

F32 = npt.NDArray[np.float32]

# (epoch, step, total_steps, loss) — the Celery worker reports these.
Progress = Callable[[int, int, int, float], None]


class TrainConfig(BaseModel):
    """Everything about a training run except the data; saved in the checkpoint."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    network: NetworkConfig = Field(default_factory=NetworkConfig)
    epochs: int = Field(10, ge=1)
    steps: int | None = Field(
        None,
        ge=1,
        description="Optimisation step budget; when set it decides the epochs "
        "(epochs_for_steps) and ``epochs`` is ignored, so a run's cost stays fixed as the "
        "data grows.",
    )
    batch_size: int = Field(2, ge=1)
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    schedule: Literal["cosine", "constant"] = "cosine"
    lovasz_weight: float = Field(1.0, ge=0)
    seed: int = 0
    device: str = "auto"
    bf16: bool = Field(
        False, description="bf16 autocast (CPU and CUDA); off by default, see docs/ENGINE.md"
    )
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    search_workers: int = Field(1, ge=-1, description="cKDTree query workers (-1: all cores).")
    calibrate: bool = Field(
        True,
        description="Fit a softmax temperature on the validation frames (when given) and "
        "store it in the checkpoint; the concordance compares confidences across teachers.",
    )
    class_weighting: ClassWeighting = Field(
        "none",
        description="Per-class cross-entropy weights from the training labels' class shares "
        "(models.class_balance): 'inverse_sqrt' lifts rare classes; 'none': every point alike.",
    )
    labeled_fraction_per_batch: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="Share of every batch drawn from the human-labeled frames (FrameRef "
        "without a confidence file), oversampled; None: plain shuffling of all frames.",
    )

    pseudo_background_weight: float = Field(
        1.0,
        ge=0,
        le=1,
        description="Detection: weight of the heatmap's background loss in pseudo-labeled "
        "frames, where an object no teacher kept reads as background; 1: as in human-labeled "
        "frames.",
    )

    @model_validator(mode="after")
    def _mixing_needs_two_per_batch(self) -> TrainConfig:
        if self.labeled_fraction_per_batch is not None and self.batch_size < 2:
            raise ValueError("labeled_fraction_per_batch needs batch_size >= 2")
        return self


def training_class_weights(
    config: TrainConfig, data: list[FrameRef], classmap: ClassMap
) -> npt.NDArray[np.float32] | None:
    """``(K,)`` cross-entropy weights of ``config.class_weighting`` from the labels ``data``
    trains on (pseudo-labels included, their ignored points not); ``None`` for "none"."""
    if config.class_weighting == "none":
        return None
    return class_weights(class_counts(data, classmap), config.class_weighting, classmap.ignore)


def _autocast(cfg: TrainConfig, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    if not cfg.bf16:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def _epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """Deterministic permutation for ``epoch`` (independent of earlier epochs: resumable)."""
    return np.random.default_rng([seed, epoch]).permutation(n)


def _batches(order: np.ndarray, size: int) -> Iterator[np.ndarray]:
    for s in range(0, len(order), size):
        yield order[s : s + size]


def _mix_split(config: TrainConfig, data: list[FrameRef]) -> tuple[np.ndarray, np.ndarray, int]:
    """Indices of human-labeled (no confidence file) and pseudo-labeled frames, and the
    number of labeled frames per batch (0: no mixing, plain batches over all frames)."""
    frac = config.labeled_fraction_per_batch
    labeled = np.array([r.confidence is None for r in data], dtype=bool)
    lab, pseudo = np.flatnonzero(labeled), np.flatnonzero(~labeled)
    if frac is None or len(lab) == 0 or len(pseudo) == 0:
        return lab, pseudo, 0
    b = config.batch_size
    return lab, pseudo, min(b - 1, max(1, round(frac * b)))


def steps_per_epoch(config: TrainConfig, data: list[FrameRef]) -> int:
    """Optimisation steps in one epoch of ``data`` under ``config``.

    Plain batches: ``ceil(len(data) / batch_size)``. With ``labeled_fraction_per_batch``
    an epoch is one pass over the pseudo-labeled frames, ``batch_size - n_l`` of them per
    batch, while the ``n_l`` labeled frames per batch cycle (oversampled) through D^l.
    """
    _, pseudo, n_l = _mix_split(config, data)
    if n_l == 0:
        return -(-len(data) // config.batch_size)
    return -(-len(pseudo) // (config.batch_size - n_l))


def epoch_batches(config: TrainConfig, data: list[FrameRef], epoch: int) -> list[np.ndarray]:
    """Index batches of ``epoch`` (deterministic in (seed, epoch) alone: resumable).

    Plain: a permutation of all frames cut into ``batch_size`` chunks. Mixed: each batch
    holds ``n_l`` labeled frames (consecutive permutations of D^l, so each labeled frame
    recurs about equally often) and ``batch_size - n_l`` pseudo-labeled ones.
    """
    lab, pseudo, n_l = _mix_split(config, data)
    if n_l == 0:
        return list(_batches(_epoch_order(len(data), config.seed, epoch), config.batch_size))
    steps = steps_per_epoch(config, data)
    rng = np.random.default_rng([config.seed, epoch, 2])
    reps = -(-steps * n_l // len(lab))
    lab_order = lab[np.concatenate([rng.permutation(len(lab)) for _ in range(reps)])]
    ps = list(
        _batches(pseudo[_epoch_order(len(pseudo), config.seed, epoch)], config.batch_size - n_l)
    )
    return [np.concatenate([lab_order[s * n_l : (s + 1) * n_l], p]) for s, p in enumerate(ps)]


def epochs_for_steps(config: TrainConfig, data: list[FrameRef], steps: int) -> int:
    """Epochs that give ``data`` about ``steps`` optimisation steps under ``config`` (at least
    one): the one steps-to-epochs rule (batch mixing included, :func:`steps_per_epoch`)."""
    return max(1, round(steps / steps_per_epoch(config, data)))


def planned_epochs(config: TrainConfig, data: list[FrameRef]) -> int:
    """Epochs a run of ``config`` on ``data`` trains: from ``steps`` when set, else ``epochs``."""
    if config.steps is None:
        return config.epochs
    return epochs_for_steps(config, data, config.steps)


def planned_steps(config: TrainConfig, data: list[FrameRef]) -> int:
    """Optimisation steps a run of ``config`` on ``data`` takes (whole epochs)."""
    return steps_per_epoch(config, data) * planned_epochs(config, data)


def with_window(cfg: TrainConfig, past: int, future: int, **over: Any) -> TrainConfig:
    """Copy of ``cfg`` with the network window set (the same encoder and backbone) and any
    top-level fields of ``over`` that are not ``None`` replaced."""
    net = NetworkConfig.model_validate({**cfg.network.model_dump(), "past": past, "future": future})
    return cfg.model_copy(
        update={"network": net, **{k: v for k, v in over.items() if v is not None}}
    )


def load_train_config(path: Path | None, num_classes: int) -> TrainConfig:
    """Training config from a YAML or JSON file (defaults without one), K set to
    ``num_classes``. Raises ``ValueError`` in one line naming the file and the first bad
    field."""
    import yaml
    from pydantic import ValidationError

    doc: dict[str, Any] = {}
    if path is not None:
        try:
            doc = yaml.safe_load(Path(path).read_text("utf-8")) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ValueError(f"{path}: cannot read training config: {exc}") from exc
        if not isinstance(doc, dict):
            raise ValueError(f"{path}: training config must be a mapping")
    net = dict(doc.get("network") or {})
    net["num_classes"] = num_classes
    try:
        return TrainConfig.model_validate({**doc, "network": net})
    except ValidationError as exc:  # one line naming the first bad field and why
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or "config"
        where = path if path is not None else "config"
        raise ValueError(f"{where}: invalid training config: {field}: {err['msg']}") from None


def evaluate_refs(
    net: torch.nn.Module, ds: WindowDataset, device: torch.device, classmap: ClassMap
) -> tuple[dict[str, Any], F32, npt.NDArray[np.int64]]:
    """Official-style mIoU of ``net`` on the labeled references of ``ds``, plus the
    concatenated logits (N, K) float32 and training-id labels (N,) for calibration."""
    ev = SegmentationEvaluator(classmap.num_classes, classmap.ignore)
    zs, ys = [], []
    for i in range(len(ds)):
        prep = ds[i]
        assert prep.labels is not None
        z = logits_of(net, prep, device)
        labels = np.asarray(prep.labels, dtype=np.int64)
        ev.add(z.argmax(1), labels)
        zs.append(z)
        ys.append(labels)
    return ev.result(classmap), np.concatenate(zs), np.concatenate(ys)


def _warm_start(net: torch.nn.Module, init: Checkpoint) -> None:
    """Load ``init``'s weights into ``net``; the first differing layer is named otherwise."""
    own, theirs = net.state_dict(), init.state_dict
    for k, v in own.items():
        w = theirs.get(k)
        if w is None or w.shape != v.shape:
            got = "missing" if w is None else f"{tuple(w.shape)}"
            raise ValueError(
                f"init checkpoint does not fit this network: {k} is {got}, "
                f"expected {tuple(v.shape)}"
            )
    if extra := sorted(set(theirs) - set(own)):
        raise ValueError(f"init checkpoint does not fit this network: unexpected {extra[0]}")
    net.load_state_dict(theirs)


def optimizer_and_schedule(
    config: TrainConfig, net: torch.nn.Module, total_steps: int
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    """Adam with ``config``'s rate and decay, and its schedule over ``total_steps`` steps
    (cosine down to 2 % of the rate, or constant)."""
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched: torch.optim.lr_scheduler.LRScheduler = (
        torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total_steps, eta_min=config.lr * 0.02)
        if config.schedule == "cosine"
        else torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    )
    return opt, sched


BatchLoss = Callable[[npt.NDArray[np.int64], np.random.Generator], torch.Tensor]
"""The loss of one batch: its indices into the training data and the epoch's augmentation
generator; the network is in train mode."""


def run_epochs(
    config: TrainConfig,
    net: torch.nn.Module,
    data: list[FrameRef],
    batch_loss: BatchLoss,
    opt: torch.optim.Optimizer,
    sched: torch.optim.lr_scheduler.LRScheduler,
    *,
    classmap_yaml: str,
    metrics: dict[str, Any],
    split: dict[str, Any] | None = None,
    start_epoch: int = 0,
    progress: Progress | None = None,
    checkpoint_path: str | Path | None = None,
) -> Checkpoint:
    """The optimisation loop every trainer shares (segmentation and detection).

    Runs epochs ``start_epoch .. planned_epochs`` of ``epoch_batches``, one optimiser and
    schedule step per batch, appends each epoch's mean loss and wall seconds to ``metrics``
    (``"loss"``, ``"epoch_seconds"``), and returns the last epoch's checkpoint (weights,
    optimiser and schedule state, so a run can resume). With ``checkpoint_path`` every epoch
    but the last is saved there; the caller saves the last after adding its validation
    metrics, so a finished file always holds them.
    """
    per_epoch = steps_per_epoch(config, data)
    epochs = planned_epochs(config, data)
    total = per_epoch * epochs
    ckpt = Checkpoint(config.network, classmap_yaml, {}, config.model_dump(mode="json"))
    step = start_epoch * per_epoch
    for epoch in range(start_epoch, epochs):
        t0 = time.perf_counter()
        net.train()
        rng = np.random.default_rng([config.seed, epoch, 1])
        losses = []
        for idx in epoch_batches(config, data, epoch):
            loss = batch_loss(idx, rng)
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            sched.step()
            step += 1
            losses.append(float(loss.detach()))
            if progress is not None:
                progress(epoch, step, total, losses[-1])
        metrics["loss"] = [*metrics.get("loss", []), float(np.mean(losses))]
        metrics["epoch_seconds"] = [*metrics.get("epoch_seconds", []), time.perf_counter() - t0]
        ckpt = Checkpoint(
            network=config.network,
            classmap_yaml=classmap_yaml,
            state_dict={k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
            train_config=config.model_dump(mode="json"),
            metrics=dict(metrics),
            split=split or {"train": [r.to_json() for r in data]},
            epoch=epoch + 1,
            optimizer=opt.state_dict(),
            scheduler=sched.state_dict(),
        )
        if checkpoint_path is not None and epoch + 1 < epochs:
            save_checkpoint(checkpoint_path, ckpt)
    return ckpt


def train(
    config: TrainConfig,
    data: list[FrameRef],
    classmap: ClassMap,
    *,
    val: list[FrameRef] | None = None,
    split: dict[str, Any] | None = None,
    progress: Progress | None = None,
    resume: Checkpoint | None = None,
    checkpoint_path: str | Path | None = None,
    init: Checkpoint | None = None,
) -> Checkpoint:
    """Train a network of ``config.network`` on ``data`` and return its checkpoint.

    ``data``: reference frames with labels (human, c = 1, or pseudo with a confidence
    file); ``val``: optional labeled frames for ``metrics["val_miou"]``; ``split``: stored
    verbatim; ``resume``: a checkpoint of the same config to continue from its epoch;
    ``checkpoint_path``: when given, the checkpoint is saved there after every epoch;
    ``init``: warm start, the weights of another checkpoint (any window: the parameters do
    not depend on it; same layer sizes and classes) with a fresh optimizer and schedule —
    e.g. a student starting from the supervised model or from the previous round's student.
    """
    if not data:
        raise ValueError("no training frames")
    if config.network.num_classes != classmap.num_classes:
        raise ValueError(
            f"network has {config.network.num_classes} classes, class map {classmap.num_classes}"
        )
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    net = build_network(config.network).to(device)
    total = planned_steps(config, data)
    opt, sched = optimizer_and_schedule(config, net, total)
    metrics: dict[str, Any] = {"loss": [], "epoch_seconds": []}
    start_epoch = 0
    if init is not None and resume is None:  # a resumed run already holds the warm weights
        _warm_start(net, init)
        metrics["init"] = {"window": init.network.window_name, "epochs": init.epoch}
    if resume is not None:
        if resume.network != config.network:
            raise ValueError("resume checkpoint was trained with a different network config")
        net.load_state_dict(resume.state_dict)
        if resume.optimizer is not None:
            opt.load_state_dict(resume.optimizer)
        if resume.scheduler is not None:
            sched.load_state_dict(resume.scheduler)
        metrics = dict(resume.metrics)
        start_epoch = resume.epoch
    ds = WindowDataset(data, config.network, classmap, workers=config.search_workers)
    weights = training_class_weights(config, data, classmap)
    if weights is not None:
        pairs = zip(classmap.class_names, weights.tolist(), strict=True)
        metrics["class_weights"] = {n: round(w, 4) for n, w in pairs}
    cw = None if weights is None else torch.from_numpy(weights).to(device)

    def batch_loss(idx: npt.NDArray[np.int64], rng: np.random.Generator) -> torch.Tensor:
        batch = collate([augment(ds[int(i)], config.augment, rng) for i in idx])
        assert batch.labels is not None and batch.weights is not None
        with _autocast(config, device):
            logits = net(batch.inp.to(device))
        return student_loss(
            logits.float(),
            batch.labels.to(device),
            batch.weights.to(device),
            lovasz_weight=config.lovasz_weight,
            class_weights=cw,
            soft=None if batch.soft is None else batch.soft.to(device),
        )

    ckpt = run_epochs(
        config, net, data, batch_loss, opt, sched, classmap_yaml=classmap.to_yaml(),
        metrics=metrics, split=split, start_epoch=start_epoch, progress=progress,
        checkpoint_path=checkpoint_path,
    )  # fmt: skip
    if val:
        val_ds = WindowDataset(val, config.network, classmap, workers=config.search_workers)
        res, z, y = evaluate_refs(net, val_ds, device, classmap)
        ckpt.metrics["val_miou"] = res["miou"]
        ckpt.metrics["val_iou"] = res["iou"]
        if config.calibrate:
            temp = fit_temperature(z, y, ignore=classmap.ignore)
            ckpt.metrics["temperature"] = temp
            ckpt.metrics["val_nll"] = {
                "raw": calibration_nll(z, y, 1.0, classmap.ignore),
                "calibrated": calibration_nll(z, y, temp, classmap.ignore),
            }
    if checkpoint_path is not None:
        save_checkpoint(checkpoint_path, ckpt)
    return ckpt
