"""Training/inference data: frame references, prepared windows, augmentation, batching.

A :class:`FrameRef` names one reference frame: its sequence folder, index, and optionally
a label file, a per-point confidence ``.npy`` and per-point soft targets that override the
sequence's own ``labels/`` (the service keeps accepted labels in blob storage;
pseudo-labels live in a ``PL`` folder). Neighbour indices are computed once per (frame,
window) and cached, because the radius search is the CPU bottleneck; augmentation is
applied afterwards with rigid (distance-preserving) transforms plus a small scale and
jitter.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from pydantic import BaseModel, ConfigDict, Field

from models.classmap import ClassMap
from models.errors import DataError, LabelCountError
from models.formats.semantickitti import read_label
from models.neighbors import gather_neighbors, voxel_subsample
from models.networks.config import NetworkConfig
from models.networks.inputs import NetInput
from models.sequence import Sequence, Window

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True)
class FrameRef:
    """One reference frame: ``sequence`` folder, frame ``index``, optional overrides.

    ``labels``: uint32 raw-id ``.label`` file to use instead of ``sequence/labels/``;
    ``confidence``: (P,) float32 ``.npy`` of per-point loss weights ``c`` (default 1);
    ``soft``: (P, K) ``.npy`` (float16 or float32) of per-point target distributions over
    the training ids, learned in place of the one-hot labels (the labels still say which
    points are ignored).
    """

    sequence: Path
    index: int
    labels: Path | None = None
    confidence: Path | None = None
    soft: Path | None = None

    def label_path(self) -> Path:
        """The label file this reference trains on (override, else the sequence's own)."""
        if self.labels is not None:
            return self.labels
        return Sequence(self.sequence).label_path(self.index)

    def to_json(self) -> dict[str, object]:
        return {
            "sequence": str(self.sequence),
            "index": self.index,
            "labels": None if self.labels is None else str(self.labels),
            "confidence": None if self.confidence is None else str(self.confidence),
            "soft": None if self.soft is None else str(self.soft),
        }


class AugmentConfig(BaseModel):
    """Random z-rotation, x-flip, isotropic scale and per-point jitter (training only)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rotate: bool = True
    flip: bool = True
    scale: tuple[float, float] = (0.95, 1.05)
    jitter: float = Field(0.01, ge=0, description="Std of Gaussian xyz jitter (m).")


@dataclass(frozen=True)
class Prepared:
    """A window ready for the network (NumPy; before augmentation).

    ``window_xyz`` (M, 3) float32 m; ``window_feat`` (M, 2) float32 (t, intensity);
    ``ref_xyz`` (R, 3) float32; ``nbr_idx`` (R, F*k) int64 into the window (padding repeats a
    real point);
    ``points`` (N, 4) float32 reference scan; ``point_to_ref`` (N,) int64;
    ``labels`` (N,) int64 training ids or None; ``weights`` (N,) float32 or None;
    ``soft`` (N, K) float32 target distributions or None (one-hot ``labels``).
    """

    window_xyz: F32
    window_feat: F32
    ref_xyz: F32
    nbr_idx: I64
    points: F32
    point_to_ref: I64
    labels: I64 | None = None
    weights: F32 | None = None
    soft: F32 | None = None


def prepare_window(window: Window, cfg: NetworkConfig, workers: int = 1) -> Prepared:
    """Voxel reference points + capped per-frame radius search for one window (no labels).

    Points of ``window`` outside the network's ``[-past, future]`` range are dropped, so a
    wide window can be shared by several teachers. The radius of each frame follows its
    time gap (``window.seconds``) when the window has times.
    """
    keep = (window.t >= -cfg.past) & (window.t <= cfg.future)
    pts = window.points[keep]
    t = window.t[keep]
    ref = t == 0
    points0 = np.ascontiguousarray(pts[ref], dtype=np.float32)
    ref_xyz, point_to_ref = voxel_subsample(points0[:, :3], cfg.encoder.voxel_size)
    enc = cfg.encoder
    offsets = cfg.offsets
    seconds = window.seconds or {}
    radii = [enc.radius(o, seconds.get(o)) for o in offsets]
    nbr = gather_neighbors(ref_xyz, pts, t, offsets, radii, enc.k, workers)
    nbr = nbr.reshape(len(ref_xyz), -1)
    # Pad empty neighbour slots with a point of the reference point's own voxel (always
    # within reach): a duplicate never changes a max-pool, so the encoder needs no mask.
    _, first = np.unique(point_to_ref, return_index=True)
    own = np.flatnonzero(ref)[first]
    nbr = np.where(nbr == len(pts), own[:, None], nbr)
    feat = np.stack([t.astype(np.float32), pts[:, 3]], axis=1)
    return Prepared(
        window_xyz=np.ascontiguousarray(pts[:, :3], dtype=np.float32),
        window_feat=feat,
        ref_xyz=ref_xyz,
        nbr_idx=nbr,
        points=points0,
        point_to_ref=point_to_ref,
    )


def select_offsets(prep: Prepared, wide: NetworkConfig, cfg: NetworkConfig) -> Prepared:
    """Restrict a window prepared for ``wide`` to the frame offsets of ``cfg``.

    Both configs must share the encoder (voxel size, radii, k) and ``cfg``'s offsets must be
    a subset of ``wide``'s; the result equals ``prepare_window`` run for ``cfg`` (same
    reference points, neighbours and window points), so teachers of one concordance share
    one search.
    """
    if wide.encoder != cfg.encoder:
        raise ValueError("select_offsets needs the same encoder config")
    missing = set(cfg.offsets) - set(wide.offsets)
    if missing:
        raise ValueError(f"offsets {sorted(missing)} are not in the prepared window")
    r, k = len(prep.ref_xyz), cfg.encoder.k
    slots = [wide.offsets.index(o) for o in cfg.offsets]
    nbr = prep.nbr_idx.reshape(r, len(wide.offsets), k)[:, slots].reshape(r, -1)
    if cfg.offsets == wide.offsets:
        return replace(prep, nbr_idx=np.ascontiguousarray(nbr))
    # The window points of the narrow window only (the backbone pools all of them into its
    # grid); the kept slots point at those alone, renumbered.
    t = prep.window_feat[:, 0]
    keep = (t >= -cfg.past) & (t <= cfg.future)
    renumber = np.cumsum(keep) - 1
    return replace(
        prep,
        window_xyz=np.ascontiguousarray(prep.window_xyz[keep]),
        window_feat=np.ascontiguousarray(prep.window_feat[keep]),
        nbr_idx=np.ascontiguousarray(renumber[nbr]),
    )


def load_targets(ref: FrameRef, n_points: int, classmap: ClassMap) -> tuple[I64, F32]:
    """Training ids (N,) int64 and weights (N,) float32 for ``ref``'s reference scan.

    Raises :class:`LabelCountError` / :class:`DataError` naming the file on a size mismatch
    or a bad confidence array.
    """
    path = ref.label_path()
    raw = read_label(path)
    if len(raw) != n_points:
        raise LabelCountError(path, f"{len(raw)} labels for {n_points} points")
    labels = classmap.to_train(raw, path)
    if ref.confidence is None:
        return labels, np.ones(n_points, np.float32)
    try:
        conf = np.load(ref.confidence, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DataError(ref.confidence, f"cannot read confidence array: {exc}") from exc
    if conf.shape != (n_points,):
        raise LabelCountError(
            ref.confidence, f"confidence shape {conf.shape}, expected ({n_points},)"
        )
    if not np.isfinite(conf).all() or (conf < 0).any() or (conf > 1).any():
        raise DataError(ref.confidence, "confidences must be finite and within [0, 1]")
    return labels, conf.astype(np.float32)


# float16 files hold each probability to about 1e-3, so a row may miss 1 by a little
_SOFT_SUM_TOL = 1e-2


def load_soft_targets(ref: FrameRef, n_points: int, num_classes: int) -> F32 | None:
    """(N, K) float32 target distributions of ``ref`` (None without a soft file).

    Raises :class:`LabelCountError` / :class:`DataError` naming the file on a shape
    mismatch or rows that are not distributions.
    """
    if ref.soft is None:
        return None
    try:
        raw = np.load(ref.soft, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DataError(ref.soft, f"cannot read soft targets: {exc}") from exc
    if raw.shape != (n_points, num_classes):
        raise LabelCountError(
            ref.soft, f"soft targets shape {raw.shape}, expected ({n_points}, {num_classes})"
        )
    soft: F32 = np.asarray(raw, dtype=np.float32)
    if not np.isfinite(soft).all() or (soft < 0).any():
        raise DataError(ref.soft, "soft targets must be finite and non-negative")
    total = soft.sum(axis=1)
    # a zero row is a point no teacher gave a real class (its label is the ignore id)
    if ((np.abs(total - 1.0) > _SOFT_SUM_TOL) & (total != 0)).any():
        raise DataError(ref.soft, "each point's soft targets must sum to 1 (or 0 if ignored)")
    return soft


class WindowDataset:
    """Prepared (cached) windows for a list of frame references and one network window."""

    def __init__(
        self,
        refs: list[FrameRef],
        cfg: NetworkConfig,
        classmap: ClassMap | None = None,
        cache_size: int = 4096,
        workers: int = 1,
    ) -> None:
        self.refs = refs
        self.cfg = cfg
        self.classmap = classmap
        self.workers = workers
        self._cache: OrderedDict[int, Prepared] = OrderedDict()
        self._cache_size = cache_size
        self._sequences: dict[Path, Sequence] = {}

    def __len__(self) -> int:
        return len(self.refs)

    def sequence(self, path: Path) -> Sequence:
        if path not in self._sequences:
            self._sequences[path] = Sequence(path)
        return self._sequences[path]

    def __getitem__(self, i: int) -> Prepared:
        hit = self._cache.get(i)
        if hit is not None:
            self._cache.move_to_end(i)
            return hit
        ref = self.refs[i]
        seq = self.sequence(ref.sequence)
        prep = prepare_window(
            seq.window(ref.index, self.cfg.past, self.cfg.future), self.cfg, self.workers
        )
        if self.classmap is not None:
            n, k = len(prep.points), self.classmap.num_classes
            labels, weights = load_targets(ref, n, self.classmap)
            soft = load_soft_targets(ref, n, k)
            prep = replace(prep, labels=labels, weights=weights, soft=soft)
        self._cache[i] = prep
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return prep


def augment(p: Prepared, aug: AugmentConfig, rng: np.random.Generator) -> Prepared:
    """Same random similarity transform for window, reference points and scan; jitter per point."""
    return augment_with_transform(p, aug, rng)[0]


def augment_with_transform(
    p: Prepared, aug: AugmentConfig, rng: np.random.Generator
) -> tuple[Prepared, F32]:
    """:func:`augment` and the (3, 3) similarity it applied to the xyz (``x' = R x``), so
    that boxes can be moved with the points."""
    angle = rng.uniform(0, 2 * np.pi) if aug.rotate else 0.0
    mirror = bool(aug.flip and rng.random() < 0.5)
    rot = (_z_rotation(angle, mirror) * rng.uniform(*aug.scale)).astype(np.float32)
    jitter = None
    if aug.jitter > 0:
        jitter = rng.normal(0, aug.jitter, p.window_xyz.shape).astype(np.float32)
    return _transformed(p, rot, jitter), rot


def _z_rotation(angle: float, mirror: bool) -> npt.NDArray[np.float64]:
    """(3, 3) rotation about z by ``angle`` rad, after y -> -y when ``mirror``."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot @ np.diag([1.0, -1.0, 1.0]) if mirror else rot


def _transformed(p: Prepared, rot: F32, jitter: F32 | None = None) -> Prepared:
    """``p`` with window, reference points and scan xyz multiplied by ``rot`` (3, 3), plus
    ``jitter`` (M, 3) on the window points; neighbour indices and features unchanged."""
    wx = p.window_xyz @ rot.T
    if jitter is not None:
        wx = wx + jitter
    pts = p.points.copy()
    pts[:, :3] = pts[:, :3] @ rot.T
    return Prepared(**{**p.__dict__, "window_xyz": wx, "ref_xyz": p.ref_xyz @ rot.T, "points": pts})


def rigid_view(p: Prepared, view: int, views: int) -> Prepared:
    """View ``view`` of ``views`` for test-time augmentation: ``p`` rotated about z by
    ``2 pi view / views``, mirrored (y -> -y) on odd views. Rigid, so the neighbour
    indices stay valid; view 0 is ``p`` itself."""
    if view == 0:
        return p
    rot = _z_rotation(2 * np.pi * view / views, mirror=view % 2 == 1)
    return _transformed(p, rot.astype(np.float32))


@dataclass(frozen=True)
class Batch:
    """Network input plus flattened targets: ``labels`` (N,) int64, ``weights`` (N,) float32,
    ``soft`` (N, K) float32 target distributions when any sample has soft targets (the
    others' rows one-hot of their labels), else None."""

    inp: NetInput
    labels: torch.Tensor | None
    weights: torch.Tensor | None
    sizes: list[int]
    soft: torch.Tensor | None = None


def collate(items: list[Prepared]) -> Batch:
    """Concatenate prepared windows; indices are offset so each sample stays separate."""
    wx, wf, rx, nb, pts, p2r, pb, wb, labs, wts = [], [], [], [], [], [], [], [], [], []
    m_total = sum(len(p.window_xyz) for p in items)
    m_off = r_off = 0
    for b, p in enumerate(items):  # loop over samples, never points
        m = len(p.window_xyz)
        wx.append(p.window_xyz)
        wf.append(p.window_feat)
        rx.append(p.ref_xyz)
        nb.append(np.where(p.nbr_idx == m, m_total, p.nbr_idx + m_off))
        pts.append(p.points)
        p2r.append(p.point_to_ref + r_off)
        pb.append(np.full(len(p.points), b, np.int64))
        wb.append(np.full(m, b, np.int64))
        if p.labels is not None and p.weights is not None:
            labs.append(p.labels)
            wts.append(p.weights)
        m_off += m
        r_off += len(p.ref_xyz)
    wx.append(np.zeros((1, 3), np.float32))  # the sentinel row
    wf.append(np.zeros((1, 2), np.float32))
    wb.append(np.full(1, -1, np.int64))
    inp = NetInput(
        window_xyz=torch.from_numpy(np.concatenate(wx)),
        window_feat=torch.from_numpy(np.concatenate(wf)),
        ref_xyz=torch.from_numpy(np.concatenate(rx)),
        nbr_idx=torch.from_numpy(np.concatenate(nb)),
        points=torch.from_numpy(np.concatenate(pts)),
        point_to_ref=torch.from_numpy(np.concatenate(p2r)),
        point_batch=torch.from_numpy(np.concatenate(pb)),
        window_batch=torch.from_numpy(np.concatenate(wb)),
        batch_size=len(items),
    )
    full = len(labs) == len(items)
    return Batch(
        inp=inp,
        labels=torch.from_numpy(np.concatenate(labs)) if full else None,
        weights=torch.from_numpy(np.concatenate(wts)) if full else None,
        sizes=[len(p.points) for p in items],
        soft=_soft_rows(items) if full else None,
    )


def _soft_rows(items: list[Prepared]) -> torch.Tensor | None:
    """(N, K) float32 soft targets of a batch, one-hot labels for samples without them;
    None when no sample has soft targets (the loss then uses the labels alone)."""
    soft = [p.soft for p in items]
    if all(s is None for s in soft):
        return None
    k = next(s for s in soft if s is not None).shape[1]
    eye = np.eye(k, dtype=np.float32)
    rows = []
    for s, p in zip(soft, items, strict=True):  # loop over samples, never points
        assert p.labels is not None
        rows.append(s if s is not None else eye[p.labels])
    return torch.from_numpy(np.concatenate(rows))
