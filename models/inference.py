"""Inference: per-point class probabilities from a checkpoint, and the pseudo-labeling
pipeline (concordance, or the CT / ensemble baselines) writing SemanticKITTI-style files.

Stable API used by the CLI and the service worker:

- ``Predictor.load(path, device="auto")`` — load once, then
  ``predict_probs(sequence, index) -> (P, K) float32`` for frame ``index`` of a sequence,
  ``predict_scan(points (N, 4)) -> (N, K) float32`` for a lone scan.
- ``pseudo_label_frames(teachers, sequence, indices, lam, theta, method)`` -> iterator of
  ``(index, PseudoLabels)``; ``write_pseudo_labels(out_root, sequence_name, frame_name, pl,
  classmap)`` writes one frame; ``pseudo_label_dataset(...)`` does all frames + manifest.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from models.atomic import atomic_write_bytes, atomic_write_text
from models.calibration import ConfidenceMap
from models.checkpoint import Checkpoint, file_sha256, load_checkpoint
from models.classmap import ClassMap
from models.concordance import (
    IGNORE_ID,
    PseudoLabels,
    apply_threshold,
    concordance,
    confidence_threshold,
    ensemble,
)
from models.dataset import Prepared, collate, prepare_window, rigid_view, select_offsets
from models.errors import DataError
from models.formats.semantickitti import write_label
from models.networks.config import NetworkConfig
from models.networks.device import resolve_device
from models.networks.registry import build_network
from models.sequence import Sequence, Window

F32 = npt.NDArray[np.float32]
Method = Literal["concordance", "ct", "ensemble"]
METHODS: tuple[str, ...] = ("concordance", "ct", "ensemble")


def _forward(net: torch.nn.Module, prep: Prepared, device: torch.device) -> torch.Tensor:
    """(N, K) float32 logits on the CPU (eval mode, no grad)."""
    net.eval()
    with torch.inference_mode():
        out: torch.Tensor = net(collate([prep]).inp.to(device)).float().cpu()
    return out


def logits_of(net: torch.nn.Module, prep: Prepared, device: torch.device) -> F32:
    """Raw logits of ``net`` on one prepared window: (N, K) float32 (eval mode, no grad)."""
    out: F32 = _forward(net, prep, device).numpy()
    return out


def probabilities(
    net: torch.nn.Module,
    prep: Prepared,
    device: torch.device,
    temperature: float = 1.0,
    views: int = 1,
) -> F32:
    """``softmax(logits / temperature)`` of ``net`` on one prepared window: (N, K) float32
    (eval mode, no grad); ``temperature`` from calibration (``models.calibration``).

    ``views`` > 1: the mean of the probabilities over that many rotated / mirrored copies
    of the window (``models.dataset.rigid_view``; test-time augmentation). One view at a
    time, so memory stays that of a single forward pass."""
    with torch.inference_mode():
        total = torch.zeros(())
        for v in range(views):
            z = _forward(net, rigid_view(prep, v, views), device)
            total = total + torch.softmax(z / temperature, dim=1)
        out: F32 = (total / views).numpy()
    return out


class Windowed:
    """A loaded network's window (``past`` and ``future`` frames of its ``config``), shared
    by the segmentation :class:`Predictor` and the detector's predictor."""

    config: NetworkConfig

    @property
    def past(self) -> int:
        return self.config.past

    @property
    def future(self) -> int:
        return self.config.future


class Predictor(Windowed):
    """A network loaded once from a checkpoint, ready to predict probabilities."""

    def __init__(
        self, ckpt: Checkpoint, device: str = "auto", path: Path | None = None, views: int = 1
    ) -> None:
        if views < 1:
            raise ValueError(f"views must be >= 1, got {views}")
        if ckpt.network.name == "concord_det":  # its forward gives boxes, not point logits
            raise DataError(path or "checkpoint", "is a detector: use it with --task detection")
        self.checkpoint = ckpt
        # test-time augmentation: probabilities averaged over this many rigid views
        self.views = views
        self.config: NetworkConfig = ckpt.network
        self.classmap: ClassMap = ckpt.classmap()
        self.device = resolve_device(device)
        self.path = path
        self.version = file_sha256(path) if path is not None else ""
        # fitted on validation frames by train() (models.calibration); 1.0 = uncalibrated
        self.temperature = float(ckpt.metrics.get("temperature", 1.0))
        net = build_network(self.config)
        net.load_state_dict(ckpt.state_dict)
        self.net = net.to(self.device).eval()

    @classmethod
    def load(cls, path: str | Path, device: str = "auto", views: int = 1) -> Predictor:
        """Load ``path`` (a checkpoint file); :class:`DataError` naming it when unreadable.
        ``views``: test-time augmentation (see :func:`probabilities`)."""
        return cls(load_checkpoint(path), device=device, path=Path(path), views=views)

    @property
    def num_classes(self) -> int:
        return self.config.num_classes

    def describe(self) -> dict[str, Any]:
        """Manifest entry: path, sha256, window, validation mIoU (if recorded)."""
        return {
            "path": str(self.path) if self.path else None,
            "sha256": self.version,
            "window": self.config.window_name,
            "val_miou": self.checkpoint.metrics.get("val_miou"),
            "temperature": self.temperature,
            "views": self.views,
        }

    def predict_window(self, window: Window) -> F32:
        """(P, K) float32 for the reference scan of ``window`` (extra frames are ignored)."""
        return self.predict_prepared(prepare_window(window, self.config))

    def predict_prepared(self, prep: Prepared) -> F32:
        """(P, K) float32 for a window already prepared for this network's config."""
        return probabilities(self.net, prep, self.device, self.temperature, self.views)

    def predict_probs(self, sequence: Sequence, index: int) -> F32:
        """(P, K) float32 class probabilities for every point of frame ``index``."""
        return self.predict_window(sequence.window(index, self.past, self.future))

    def predict_scan(self, points: npt.NDArray[np.float32]) -> F32:
        """(N, K) float32 for a lone scan ``points`` (N, 4) with no temporal context."""
        return self.predict_window(Window.of_scan(points))


def combine(
    probs: F32,
    method: Method,
    lam: float,
    theta: float | None,
    ct_teacher: int = 0,
    confidence_map: ConfidenceMap | None = None,
) -> PseudoLabels:
    """Pseudo-labels from ``probs`` (T, P, K) float32 by ``method``.

    ``concordance``: the concordance rule over all teachers; ``ct``: teacher ``ct_teacher``
    alone with a confidence threshold; ``ensemble``: mean of probabilities. A
    ``confidence_map`` (fitted on validation frames, ``models.calibration``) replaces each
    confidence by the share of right pseudo-labels it stands for, before the ``theta`` cut.
    """
    if method == "concordance":
        pl = concordance(probs, lam=lam, theta=None)
    elif method == "ct":
        pl = confidence_threshold(probs[ct_teacher], theta=None)
    elif method == "ensemble":
        pl = ensemble(probs, theta=None)
    else:
        raise ValueError(f"unknown pseudo-label method {method!r}; choose from {METHODS}")
    if confidence_map is not None:
        pl = replace(pl, confidence=confidence_map(pl.confidence))
    return pl if theta is None else apply_threshold(pl, theta, num_classes=probs.shape[2])


def soft_targets(
    probs: F32, pl: PseudoLabels, method: Method, ct_teacher: int = 0, ignore_id: int = IGNORE_ID
) -> F32:
    """(P, K) float32 target distributions that ``method``'s pseudo-labels ``pl`` stand for,
    from the teachers' ``probs`` (T, P, K): the strongest teacher's probabilities
    (``concordance``: the teacher the label comes from), teacher ``ct_teacher``'s (``ct``)
    or the mean (``ensemble``). The ignore class gets no mass (it is never a target) and
    each row is renormalised."""
    if method == "concordance":
        q = probs[pl.strongest.astype(np.int64), np.arange(probs.shape[1])]
    elif method == "ct":
        q = probs[ct_teacher]
    elif method == "ensemble":
        q = probs.mean(axis=0)
    else:
        raise ValueError(f"unknown pseudo-label method {method!r}; choose from {METHODS}")
    q = np.array(q, dtype=np.float32)
    q[:, ignore_id] = 0.0
    # a point whose teacher put all its mass on the ignore class keeps a zero row: its
    # label is the ignore id, so the loss skips it
    total = q.sum(axis=1, keepdims=True)
    out: F32 = np.divide(q, total, out=np.zeros_like(q), where=total > 0)
    return out


def pseudo_label_frames(
    teachers: list[Predictor],
    sequence: Sequence,
    indices: Iterable[int],
    lam: float = 0.1,
    theta: float | None = None,
    method: Method = "concordance",
    ct_teacher: int = 0,
    confidence_map: ConfidenceMap | None = None,
) -> Iterator[tuple[int, PseudoLabels]]:
    """Yield ``(index, PseudoLabels)`` per frame; one widest window is built and shared
    (``confidence_map``: see :func:`combine`)."""
    if not teachers:
        raise ValueError("at least one teacher is needed")
    past = max(t.past for t in teachers)
    future = max(t.future for t in teachers)
    for i in indices:
        window = sequence.window(i, past, future)
        probs = np.stack(teacher_probs(teachers, window))
        yield i, combine(probs, method, lam, theta, ct_teacher, confidence_map)


def teacher_probs(teachers: list[Predictor], window: Window) -> list[F32]:
    """Each teacher's (P, K) float32 on ``window``; teachers with the same encoder share one
    voxel subsampling and neighbour search (the CPU bottleneck) over their widest window."""
    out: list[F32 | None] = [None] * len(teachers)
    groups: dict[str, list[int]] = {}
    for j, t in enumerate(teachers):
        groups.setdefault(t.config.encoder.model_dump_json(), []).append(j)
    for members in groups.values():
        cfgs = [teachers[j].config for j in members]
        wide = cfgs[0].model_copy(
            update={"past": max(c.past for c in cfgs), "future": max(c.future for c in cfgs)}
        )
        prep = prepare_window(window, wide)
        for j in members:
            out[j] = teachers[j].predict_prepared(select_offsets(prep, wide, teachers[j].config))
    return [p for p in out if p is not None]


def _npy_bytes(arr: npt.NDArray[Any]) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def write_pseudo_labels(
    out_root: str | Path,
    sequence_name: str,
    frame_name: str,
    pl: PseudoLabels,
    classmap: ClassMap,
    soft: F32 | None = None,
) -> None:
    """Write one frame under ``out_root/sequences/SS/``: ``predictions/NNNNNN.label`` (uint32
    raw ids, ignore -> 0), ``confidence/NNNNNN.npy`` (P,) float32, ``votes/NNNNNN.npy`` (P,)
    uint8 agreement counts and, with ``soft`` (P, K) target distributions
    (:func:`soft_targets`), ``soft/NNNNNN.npy`` float16. Each file is written atomically."""
    base = Path(out_root) / "sequences" / sequence_name
    if soft is not None:
        atomic_write_bytes(base / "soft" / f"{frame_name}.npy", _npy_bytes(soft.astype(np.float16)))
    raw = np.where(pl.label == 0, np.uint32(0), classmap.to_raw(pl.label)).astype(np.uint32)
    write_label(base / "predictions" / f"{frame_name}.label", raw)
    atomic_write_bytes(
        base / "confidence" / f"{frame_name}.npy", _npy_bytes(pl.confidence.astype(np.float32))
    )
    atomic_write_bytes(base / "votes" / f"{frame_name}.npy", _npy_bytes(pl.votes.astype(np.uint8)))


@dataclass(frozen=True)
class PseudoLabelPaths:
    """Where :func:`write_pseudo_labels` puts a frame's files."""

    labels: Path
    confidence: Path
    votes: Path
    soft: Path  # only with soft targets

    @classmethod
    def of(cls, out_root: str | Path, sequence_name: str, frame_name: str) -> PseudoLabelPaths:
        base = Path(out_root) / "sequences" / sequence_name
        return cls(
            base / "predictions" / f"{frame_name}.label",
            base / "confidence" / f"{frame_name}.npy",
            base / "votes" / f"{frame_name}.npy",
            base / "soft" / f"{frame_name}.npy",
        )


def best_teacher(teachers: list[Predictor]) -> int:
    """Index of the teacher with the highest recorded validation mIoU (else the first)."""
    scores = [t.checkpoint.metrics.get("val_miou") for t in teachers]
    if all(s is None for s in scores):
        return 0
    return int(np.argmax([-1.0 if s is None else float(s) for s in scores]))


def pseudo_label_dataset(
    teachers: list[Predictor],
    frames: dict[Path, list[int]],
    out_root: str | Path,
    lam: float = 0.1,
    theta: float | None = 0.9,
    method: Method = "concordance",
    progress: Callable[[int, int], None] | None = None,
    extra: dict[str, Any] | None = None,
    confidence_map: ConfidenceMap | None = None,
) -> dict[str, Any]:
    """Pseudo-label ``frames`` (sequence folder -> frame indices) into ``out_root``.

    Writes every frame's files, then ``out_root/manifest.json`` last (so a manifest means a
    complete folder). Returns the manifest: teachers (path, sha256, window), method,
    lambda, theta, frame/point counts, coverage (fraction of points not ignored) and
    ``class_points`` (pseudo-labeled points per class: a class with none cannot be learned
    from this folder), plus ``extra`` entries (e.g. the labeled split, so a student can be
    trained from the folder). ``confidence_map``: the written confidences are the mapped
    ones (:func:`combine`), and the manifest records the map.
    """
    if method not in METHODS:
        raise ValueError(f"unknown pseudo-label method {method!r}; choose from {METHODS}")
    classmap = teachers[0].classmap
    for t in teachers[1:]:
        if t.classmap.learning_map_inv != classmap.learning_map_inv:
            raise DataError(
                t.path or "<teacher>", "teachers were trained with different class maps"
            )
    ct = best_teacher(teachers)
    total = sum(len(v) for v in frames.values())
    done = points = 0
    per_class = np.zeros(classmap.num_classes, dtype=np.int64)
    per_seq: dict[str, list[int]] = {}
    for root, indices in frames.items():
        seq = Sequence(root)
        for i, pl in pseudo_label_frames(
            teachers, seq, indices, lam, theta, method, ct, confidence_map
        ):
            write_pseudo_labels(out_root, seq.name, seq.frame_names[i], pl, classmap)
            per_seq.setdefault(seq.name, []).append(i)
            points += len(pl.label)
            per_class += np.bincount(pl.label, minlength=classmap.num_classes)
            done += 1
            if progress is not None:
                progress(done, total)
    kept = int(per_class.sum() - per_class[0])  # every point not written as ignore (0)
    manifest: dict[str, Any] = {
        "format": "concord-pseudo-labels/1",
        "method": method,
        "lambda": lam,
        "theta": theta,
        "confidence_map": None if confidence_map is None else confidence_map.to_dict(),
        "teachers": [t.describe() for t in teachers],
        "ct_teacher": ct if method == "ct" else None,
        "classmap_yaml": classmap.to_yaml(),
        "counts": {"frames": done, "points": points, "labeled_points": kept},
        "coverage": kept / points if points else 0.0,
        "class_points": {
            classmap.class_names[k]: int(per_class[k]) for k in classmap.evaluated_ids
        },
        "frames": per_seq,
        "sources": {Path(r).name: str(r) for r in frames},
        **(extra or {}),
    }
    atomic_write_text(Path(out_root) / "manifest.json", json.dumps(manifest, indent=2))
    return manifest
