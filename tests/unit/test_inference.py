"""Inference: Predictor, pseudo-labeling pipeline and the files it writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from models.classmap import ClassMap
from models.concordance import concordance
from models.dataset import prepare_window, rigid_view
from models.errors import DataError
from models.formats.semantickitti import read_label
from models.inference import (
    Predictor,
    PseudoLabelPaths,
    combine,
    pseudo_label_dataset,
    pseudo_label_frames,
    soft_targets,
    write_pseudo_labels,
)
from models.sequence import Sequence
from tests.unit.engine_data import tiny_teachers

CM = ClassMap.builtin()


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    return tiny_teachers(tmp_path_factory.mktemp("inf"))


def test_predict_probs_shape_and_normalised(setup: tuple[Path, list[Path]]) -> None:
    seq, paths = setup
    pred = Predictor.load(paths[1], device="cpu")
    assert (pred.past, pred.future, pred.num_classes) == (2, 2, 20)
    probs = pred.predict_probs(Sequence(seq), 0)  # window clipped at the start
    assert probs.shape == (500, 20) and probs.dtype == np.float32
    np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-5)
    assert probs[:, 0].max() < 1e-6
    lone = pred.predict_scan(Sequence(seq).scan(3))
    assert lone.shape == (500, 20)
    assert len(pred.version) == 64


def test_rigid_views_keep_every_distance_and_view_zero_is_the_window(
    setup: tuple[Path, list[Path]],
) -> None:
    seq, paths = setup
    pred = Predictor.load(paths[1], device="cpu")
    prep = prepare_window(Sequence(seq).window(2, 2, 2), pred.config)
    assert rigid_view(prep, 0, 4) is prep
    for v in (1, 2, 3):
        view = rigid_view(prep, v, 4)
        assert not np.allclose(view.window_xyz, prep.window_xyz)
        # rigid: distances from each reference point to its neighbours are unchanged, so
        # the neighbour indices found on the original window stay valid
        d0 = np.linalg.norm(prep.window_xyz[prep.nbr_idx] - prep.ref_xyz[:, None], axis=2)
        d1 = np.linalg.norm(view.window_xyz[view.nbr_idx] - view.ref_xyz[:, None], axis=2)
        np.testing.assert_allclose(d0, d1, atol=1e-4)
        np.testing.assert_array_equal(view.points[:, 3], prep.points[:, 3])  # intensity


def test_views_average_the_probabilities_of_rigid_copies(
    setup: tuple[Path, list[Path]],
) -> None:
    seq, paths = setup
    plain = Predictor.load(paths[1], device="cpu")
    tta = Predictor.load(paths[1], device="cpu", views=4)
    s = Sequence(seq)
    prep = prepare_window(s.window(3, 2, 2), plain.config)
    want = np.mean([plain.predict_prepared(rigid_view(prep, v, 4)) for v in range(4)], axis=0)
    got = tta.predict_probs(s, 3)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(got.sum(1), 1.0, atol=1e-5)
    assert not np.allclose(got, plain.predict_probs(s, 3))  # the views do differ
    assert tta.describe()["views"] == 4
    with pytest.raises(ValueError, match="views"):
        Predictor.load(paths[1], device="cpu", views=0)


def test_pseudo_label_frames_is_the_concordance_of_teacher_probs(
    setup: tuple[Path, list[Path]],
) -> None:
    seq, paths = setup
    teachers = [Predictor.load(p, "cpu") for p in paths]
    s = Sequence(seq)
    got = dict(pseudo_label_frames(teachers, s, [3, 4], lam=0.1, theta=0.5))
    assert sorted(got) == [3, 4]
    probs = np.stack([t.predict_probs(s, 3) for t in teachers])
    want = concordance(probs, lam=0.1, theta=0.5)
    np.testing.assert_array_equal(got[3].label, want.label)
    np.testing.assert_allclose(got[3].confidence, want.confidence, atol=1e-6)


@pytest.mark.parametrize("method", ["concordance", "ct", "ensemble"])
def test_pseudo_label_dataset_files_and_manifest(
    setup: tuple[Path, list[Path]], tmp_path: Path, method: str
) -> None:
    seq, paths = setup
    teachers = [Predictor.load(p, "cpu") for p in paths]
    out = tmp_path / "PL"
    calls: list[tuple[int, int]] = []
    man = pseudo_label_dataset(
        teachers,
        {seq: [2, 3, 4]},
        out,
        lam=0.1,
        theta=0.3,
        method=method,
        progress=lambda d, t: calls.append((d, t)),
    )  # type: ignore[arg-type]
    assert calls[-1] == (3, 3)
    base = out / "sequences" / "00"
    kept = 0
    per_class = np.zeros(CM.num_classes, dtype=np.int64)
    for name in ("000002", "000003", "000004"):
        lab = read_label(base / "predictions" / f"{name}.label")
        conf = np.load(base / "confidence" / f"{name}.npy")
        votes = np.load(base / "votes" / f"{name}.npy")
        assert lab.dtype == np.uint32 and conf.dtype == np.float32 and votes.dtype == np.uint8
        assert lab.shape == conf.shape == votes.shape == (500,)
        # raw ids: every value is a raw id of the map; ignored points (c < theta) are raw 0
        train_ids = CM.to_train(lab)
        assert ((conf < 0.3) == (train_ids == 0)).all()
        assert set(np.unique(lab).tolist()) <= set(CM.learning_map) and votes.max() <= 2
        kept += int((lab != 0).sum())
        per_class += np.bincount(train_ids, minlength=CM.num_classes)
    disk = json.loads((out / "manifest.json").read_text())
    assert disk == json.loads(json.dumps(man))
    assert disk["method"] == method and disk["lambda"] == 0.1 and disk["theta"] == 0.3
    assert disk["counts"] == {"frames": 3, "points": 1500, "labeled_points": kept}
    assert disk["coverage"] == pytest.approx(kept / 1500)
    assert disk["class_points"] == {CM.class_names[k]: per_class[k] for k in CM.evaluated_ids}
    assert sum(disk["class_points"].values()) == kept
    assert [t["sha256"] for t in disk["teachers"]] == [t.version for t in teachers]
    assert disk["frames"] == {"00": [2, 3, 4]}


def test_bad_inputs_are_named(setup: tuple[Path, list[Path]], tmp_path: Path) -> None:
    seq, paths = setup
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match=r"junk\.pt"):
        Predictor.load(junk)
    with pytest.raises(DataError, match=r"missing\.pt"):
        Predictor.load(tmp_path / "missing.pt")
    teachers = [Predictor.load(paths[0], "cpu")]
    with pytest.raises(ValueError, match="method"):
        pseudo_label_dataset(teachers, {seq: [1]}, tmp_path / "x", method="vote")  # type: ignore[arg-type]
    assert not (tmp_path / "x").exists()


def test_soft_targets_are_the_distribution_each_method_labels_from(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    probs = rng.dirichlet(np.ones(5), size=(3, 40)).astype(np.float32)  # (T, P, K)
    probs[1, 0] = [0.9, 0.1, 0.0, 0.0, 0.0]  # mostly the ignore class
    pl = combine(probs, "concordance", 0.1, None)
    q = soft_targets(probs, pl, "concordance")
    assert q.shape == (40, 5) and (q[:, 0] == 0).all()
    np.testing.assert_allclose(q.sum(1), 1.0, atol=1e-6)
    # the concordance's rows come from the teacher its label comes from, ignore mass removed
    t = pl.strongest.astype(int)
    want = probs[t, np.arange(40), 1:] / probs[t, np.arange(40), 1:].sum(1, keepdims=True)
    np.testing.assert_allclose(q[:, 1:], want, rtol=1e-5)
    ct = soft_targets(probs, combine(probs, "ct", 0.1, None, ct_teacher=2), "ct", ct_teacher=2)
    np.testing.assert_allclose(ct[:, 1:].argmax(1), probs[2, :, 1:].argmax(1))
    ens = soft_targets(probs, combine(probs, "ensemble", 0.1, None), "ensemble")
    mean = probs.mean(0)[:, 1:]
    np.testing.assert_allclose(ens[:, 1:], mean / mean.sum(1, keepdims=True), rtol=1e-5)
    # a row with all its mass on the ignore class stays zero (its point is ignored)
    only_ignore = np.zeros((1, 2, 5), np.float32)
    only_ignore[0, :, 0] = 1.0
    z = soft_targets(only_ignore, combine(only_ignore, "ct", 0.1, None), "ct")
    assert (z == 0).all()
    with pytest.raises(ValueError, match="unknown pseudo-label method"):
        soft_targets(probs, pl, "vote")  # type: ignore[arg-type]
    # written as float16 beside the labels, where PseudoLabelPaths says
    write_pseudo_labels(tmp_path, "00", "000007", pl, CM, soft=np.eye(CM.num_classes)[pl.label])
    paths = PseudoLabelPaths.of(tmp_path, "00", "000007")
    back = np.load(paths.soft)
    assert back.dtype == np.float16 and back.shape == (40, CM.num_classes)
    write_pseudo_labels(tmp_path, "00", "000008", pl, CM)
    assert not PseudoLabelPaths.of(tmp_path, "00", "000008").soft.exists()
