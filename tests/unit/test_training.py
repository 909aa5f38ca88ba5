"""Training: loss goes down, determinism, resume, progress, checkpoints, confidence weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models.checkpoint import load_checkpoint
from models.classmap import ClassMap
from models.dataset import AugmentConfig, FrameRef, WindowDataset, load_targets
from models.errors import DataError, LabelCountError
from models.formats.semantickitti import write_label
from models.training import TrainConfig, epoch_batches, steps_per_epoch, train
from tests.unit.engine_data import make_sequence, tiny_network

CM = ClassMap.builtin()


@pytest.fixture(scope="module")
def seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sequence(tmp_path_factory.mktemp("train") / "00", frames=4, points=600)


def _cfg(**over: object) -> TrainConfig:
    base = TrainConfig(network=tiny_network(past=1, future=1), epochs=2, batch_size=2, device="cpu")
    return base.model_copy(update=over)


def _same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_loss_decreases_when_overfitting_one_frame(seq: Path) -> None:
    cfg = _cfg(
        epochs=30,
        batch_size=1,
        lr=1e-2,
        schedule="constant",
        augment=AugmentConfig(rotate=False, flip=False, jitter=0.0),
    )
    ckpt = train(cfg, [FrameRef(seq, 1)], CM, val=[FrameRef(seq, 1)])
    losses = ckpt.metrics["loss"]
    assert losses[-1] < 0.6 * losses[0]
    assert ckpt.metrics["val_miou"] > 0.1  # 4 of 19 classes present: the mIoU ceiling is ~0.21


def test_same_seed_same_weights_and_different_seed_differs(seq: Path) -> None:
    refs = [FrameRef(seq, i) for i in range(3)]
    a = train(_cfg(), refs, CM)
    b = train(_cfg(), refs, CM)
    c = train(_cfg(seed=1), refs, CM)
    assert _same_weights(a.state_dict, b.state_dict)
    assert not _same_weights(a.state_dict, c.state_dict)


def test_resume_after_interruption_continues_exactly(seq: Path, tmp_path: Path) -> None:
    refs = [FrameRef(seq, i) for i in range(3)]
    full = train(_cfg(epochs=2), refs, CM)
    path = tmp_path / "run.pt"

    def crash(epoch: int, step: int, total: int, loss: float) -> None:
        if step == 3:  # first step of epoch 2: epoch 1 is already saved
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(_cfg(epochs=2), refs, CM, progress=crash, checkpoint_path=path)
    saved = load_checkpoint(path)
    assert saved.epoch == 1
    resumed = train(_cfg(epochs=2), refs, CM, resume=saved)
    assert resumed.epoch == 2 and len(resumed.metrics["loss"]) == 2
    for k in full.state_dict:
        assert torch.allclose(
            full.state_dict[k].float(), resumed.state_dict[k].float(), atol=1e-6
        ), k


def test_progress_callback_and_checkpoint_contents(seq: Path, tmp_path: Path) -> None:
    seen: list[tuple[int, int, int, float]] = []
    refs = [FrameRef(seq, i) for i in range(3)]
    path = tmp_path / "run.pt"
    ckpt = train(
        _cfg(),
        refs,
        CM,
        progress=lambda *a: seen.append(a),
        checkpoint_path=path,
        split={"labeled": {str(seq): [0, 1, 2]}},
    )
    assert [s[1] for s in seen] == [1, 2, 3, 4] and all(s[2] == 4 for s in seen)
    assert [s[0] for s in seen] == [0, 0, 1, 1] and all(np.isfinite(s[3]) for s in seen)
    back = load_checkpoint(path)
    assert back.network == ckpt.network and back.epoch == 2
    assert back.classmap().learning_map == CM.learning_map
    assert back.split == {"labeled": {str(seq): [0, 1, 2]}}
    assert back.train_config["lr"] == 1e-3 and back.optimizer is not None
    assert _same_weights(back.state_dict, ckpt.state_dict)


def test_zero_confidence_frames_do_not_train(seq: Path, tmp_path: Path) -> None:
    """Pseudo-labels with c = 0 contribute nothing: the loss is 0, weights stay put."""
    n = len(np.fromfile(seq / "velodyne" / "000002.bin", dtype=np.float32)) // 4
    conf = tmp_path / "c.npy"
    np.save(conf, np.zeros(n, np.float32))
    cfg = _cfg(epochs=1, batch_size=1)
    ckpt = train(cfg, [FrameRef(seq, 2, confidence=conf)], CM)
    assert ckpt.metrics["loss"] == [0.0]


def test_label_override_and_bad_sizes_are_named(seq: Path, tmp_path: Path) -> None:
    n = len(np.fromfile(seq / "velodyne" / "000000.bin", dtype=np.float32)) // 4
    over = tmp_path / "over.label"
    write_label(over, np.full(n, 50, np.uint32))  # everything "building"
    labels, weights = load_targets(FrameRef(seq, 0, labels=over), n, CM)
    assert (labels == CM.learning_map[50]).all() and (weights == 1).all()
    short = tmp_path / "short.label"
    write_label(short, np.full(n - 1, 50, np.uint32))
    with pytest.raises(LabelCountError, match=r"short\.label"):
        WindowDataset([FrameRef(seq, 0, labels=short)], tiny_network(), CM)[0]
    bad = tmp_path / "bad.npy"
    np.save(bad, np.full(n, 2.0, np.float32))
    with pytest.raises(DataError, match=r"bad\.npy"):
        load_targets(FrameRef(seq, 0, confidence=bad), n, CM)


def test_class_count_mismatch_is_refused(seq: Path) -> None:
    with pytest.raises(ValueError, match="classes"):
        train(_cfg(network=tiny_network(num_classes=5)), [FrameRef(seq, 0)], CM)


def _mixed_refs(seq: Path, tmp_path: Path) -> list[FrameRef]:
    """Frame 0 human-labeled, frames 1-3 pseudo-labeled (own labels, c = 0.5)."""
    refs = [FrameRef(seq, 0)]
    for i in (1, 2, 3):
        n = len(np.fromfile(seq / "velodyne" / f"{i:06d}.bin", dtype=np.float32)) // 4
        conf = tmp_path / f"c{i}.npy"
        np.save(conf, np.full(n, 0.5, np.float32))
        refs.append(FrameRef(seq, i, confidence=conf))
    return refs


def test_labeled_fraction_per_batch_mixes_every_batch(seq: Path, tmp_path: Path) -> None:
    refs = _mixed_refs(seq, tmp_path)
    fake = refs + [FrameRef(seq, 9, confidence=refs[1].confidence) for _ in range(5)]  # 1 + 8
    cfg = _cfg(batch_size=4, labeled_fraction_per_batch=0.5)
    assert steps_per_epoch(cfg, fake) == 4  # 8 pseudo frames, 2 per batch
    for epoch in (0, 1):
        batches = epoch_batches(cfg, fake, epoch)
        assert [len(b) for b in batches] == [4, 4, 4, 4]
        assert all((b[:2] == 0).all() for b in batches)  # the one labeled frame, oversampled
        assert sorted(np.concatenate([b[2:] for b in batches])) == list(range(1, 9))
    assert not all(
        (a == b).all()
        for a, b in zip(epoch_batches(cfg, fake, 0), epoch_batches(cfg, fake, 1), strict=True)
    )
    plain = _cfg(batch_size=4)
    assert steps_per_epoch(plain, fake) == 3
    assert sorted(np.concatenate(epoch_batches(plain, fake, 0))) == list(range(9))
    # only one kind of frame present: plain batches, whatever the option says
    assert steps_per_epoch(cfg, refs[1:]) == 1
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=1, labeled_fraction_per_batch=0.5)


def test_labeled_fraction_per_batch_trains_deterministically(seq: Path, tmp_path: Path) -> None:
    refs = _mixed_refs(seq, tmp_path)
    cfg = _cfg(epochs=1, batch_size=2, labeled_fraction_per_batch=0.5)
    seen: list[tuple[int, int]] = []
    a = train(cfg, refs, CM, progress=lambda e, s, t, loss: seen.append((s, t)))
    assert seen == [(1, 3), (2, 3), (3, 3)]  # 3 pseudo frames, 1 per batch
    b = train(cfg, refs, CM)
    assert _same_weights(a.state_dict, b.state_dict)
    c = train(_cfg(epochs=1, batch_size=2), refs, CM)
    assert not _same_weights(a.state_dict, c.state_dict)


def test_warm_start_takes_the_weights_of_any_window_and_refuses_other_layers(seq: Path) -> None:
    refs = [FrameRef(seq, i) for i in range(3)]
    teacher = train(_cfg(), refs, CM)  # T_{-1:1}
    # a single-scan student from the teacher's weights; a vanishing lr keeps them
    student_cfg = _cfg(network=tiny_network(), lr=1e-12, schedule="constant", epochs=1)
    warm = train(student_cfg, refs, CM, init=teacher)
    cold = train(student_cfg, refs, CM)
    for k, v in teacher.state_dict.items():
        torch.testing.assert_close(warm.state_dict[k], v, rtol=0, atol=1e-6)
    assert not _same_weights(warm.state_dict, cold.state_dict)
    assert warm.metrics["init"] == {"window": "-1:1", "epochs": 2}
    wider = tiny_network().model_copy(
        update={"backbone": tiny_network().backbone.model_copy(update={"head_channels": 24})}
    )
    with pytest.raises(ValueError, match="init checkpoint does not fit this network"):
        train(_cfg(network=wider), refs, CM, init=teacher)


def test_class_weighting_weights_rare_classes_and_records_the_weights(seq: Path) -> None:
    refs = [FrameRef(seq, i) for i in range(3)]
    ckpt = train(_cfg(epochs=1, class_weighting="inverse_sqrt"), refs, CM)
    w = ckpt.metrics["class_weights"]
    counts = np.zeros(CM.num_classes, np.int64)
    for r in refs:
        counts += np.bincount(load_targets(r, 600, CM)[0], minlength=CM.num_classes)
    names = CM.class_names
    seen = [k for k in CM.evaluated_ids if counts[k]]
    assert w[names[0]] == 0 and all(w[names[k]] > 0 for k in seen)
    rarest, commonest = min(seen, key=lambda k: counts[k]), max(seen, key=lambda k: counts[k])
    assert counts[rarest] < counts[commonest] and w[names[rarest]] > w[names[commonest]]
    assert "class_weights" not in train(_cfg(epochs=1), refs, CM).metrics


def test_soft_targets_train_in_place_of_the_labels_and_bad_files_are_named(
    seq: Path, tmp_path: Path
) -> None:
    n = len(np.fromfile(seq / "velodyne" / "000001.bin", dtype=np.float32)) // 4
    k = CM.num_classes
    labels, _ = load_targets(FrameRef(seq, 1), n, CM)
    one_hot = tmp_path / "one_hot.npy"
    np.save(one_hot, np.eye(k, dtype=np.float16)[labels])
    # one-hot soft targets (float16, as the pseudo-labeler writes them) train exactly as
    # the labels do; a frame without soft targets in the same batch gets one-hot rows
    cfg = _cfg(epochs=1, batch_size=2)
    plain = train(cfg, [FrameRef(seq, 1), FrameRef(seq, 2)], CM)
    soft = train(cfg, [FrameRef(seq, 1, soft=one_hot), FrameRef(seq, 2)], CM)
    assert soft.metrics["loss"] == pytest.approx(plain.metrics["loss"], rel=1e-5)
    # uniform targets over the real classes are another loss
    uniform = tmp_path / "uniform.npy"
    rows = np.full((n, k), 1.0 / (k - 1), np.float32)
    rows[:, 0] = 0.0
    np.save(uniform, rows)
    other = train(cfg, [FrameRef(seq, 1, soft=uniform), FrameRef(seq, 2)], CM)
    assert other.metrics["loss"] != pytest.approx(plain.metrics["loss"], rel=1e-3)
    # a zero row (a point no teacher gave a real class, so ignored) is a valid file
    zero = tmp_path / "zero.npy"
    np.save(zero, np.where(np.arange(n)[:, None] == 0, 0.0, rows).astype(np.float16))
    assert (WindowDataset([FrameRef(seq, 1, soft=zero)], tiny_network(), CM)[0].soft[0] == 0).all()
    for name, arr, why in (
        ("short.npy", rows[:-1], "shape"),
        ("negative.npy", -rows, "non-negative"),
        ("half.npy", rows / 2, "sum to 1"),
    ):
        np.save(tmp_path / name, arr)
        with pytest.raises((DataError, LabelCountError), match=f"{name}.*{why}"):
            WindowDataset([FrameRef(seq, 1, soft=tmp_path / name)], tiny_network(), CM)[0]
