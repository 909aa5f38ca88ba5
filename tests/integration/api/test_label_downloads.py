"""Pseudo-label and model downloads: label sets are written through the worker's storage
functions (:mod:`app.db.labelsets`), downloaded over HTTP and scored with models/metrics."""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.db.labelsets import create_label_set, write_label_set_frame
from app.db.session import dispose_all, session_scope
from app.db.tables import FrameRow, LabelSetFrame, ModelVersion, SequenceRow
from app.storage import BlobStore
from models.classmap import ClassMap
from models.inference import PseudoLabelPaths
from models.metrics import SegmentationEvaluator, evaluate_folders
from models.sequence import Sequence
from tests.integration.api.archives import copy_sequence
from tests.integration.api.conftest import Api, assert_problem

WRONG_SHARE = 0.3  # share of points the second model gets wrong (with low confidence)
PARAMS = {"theta": 0.5, "lambda": 0.1, "method": "concordance", "n_teachers": 3}


@pytest.fixture(scope="module")
def world(
    api: Api, synth_seq: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[dict[str, Any]]:
    """A project with sequence 00 and two pseudo label sets (model 1 exact, model 2 noisy)."""
    pid = api.create_project("labels")
    sid = api.upload(pid, copy_sequence(synth_seq, tmp_path_factory.mktemp("l") / "00"))["id"]
    local = Sequence(synth_seq)
    store = BlobStore(api.server.storage_dir)
    ckpt = b"checkpoint-bytes" * 100
    rng = np.random.default_rng(3)
    truth: dict[str, Any] = {"gt": {}, "noisy": {}, "conf": {}, "votes": {}, "votes_exact": {}}
    with session_scope(api.server.database_url) as s:
        mv1 = ModelVersion(
            project_id=pid,
            role="teacher",
            window_past=1,
            window_future=1,
            metrics={"miou": 0.5},
            checkpoint_blob=store.put_bytes(ckpt),
        )
        mv2 = ModelVersion(
            project_id=pid,
            role="student",
            window_past=2,
            window_future=0,
            metrics={"miou": 0.4},
            promoted=True,
        )
        s.add_all([mv1, mv2])
        s.flush()
        exact = create_label_set(s, pid, "pseudo", model_version_id=mv1.id, params=PARAMS)
        noisy = create_label_set(s, pid, "pseudo", model_version_id=mv2.id, params=PARAMS)
        frames = list(
            s.query(FrameRow).filter(FrameRow.sequence_id == sid).order_by(FrameRow.index)
        )
        for f in frames[:5]:  # frame 5 gets no pseudo label
            gt = local.labels(f.index)
            assert gt is not None
            n = len(gt)
            wrong = rng.random(n) < WRONG_SHARE
            bad = np.where(wrong, np.where(gt == 40, 50, 40).astype(np.uint32), gt)
            conf = np.where(wrong, 0.2, 0.9).astype(np.float32)
            # Three teachers voted (gt, bad, gt); votes = how many chose the stored label.
            teacher_ids = np.stack([gt, bad, gt])
            votes_exact = (teacher_ids == gt).sum(axis=0).astype(np.uint8)  # 2 or 3
            votes = (teacher_ids == bad).sum(axis=0).astype(np.uint8)  # 1 or 3
            write_label_set_frame(
                s,
                store,
                exact.id,
                f.id,
                gt,
                np.ones(n, np.float32),
                votes_exact,
                theta=0.5,
                n_teachers=3,
            )
            write_label_set_frame(
                s, store, noisy.id, f.id, bad, conf, votes, theta=0.5, n_teachers=3
            )
            truth["gt"][f.name], truth["noisy"][f.name] = gt, bad
            truth["conf"][f.name], truth["votes"][f.name] = conf, votes
            truth["votes_exact"][f.name] = votes_exact
        # Writing a frame again replaces it (the worker's idempotent re-run).
        write_label_set_frame(
            s,
            store,
            noisy.id,
            frames[0].id,
            truth["noisy"]["000000"],
            truth["conf"]["000000"],
            truth["votes"]["000000"],
            theta=0.5,
            n_teachers=3,
        )
        ids = {"mv1": mv1.id, "mv2": mv2.id, "set_exact": exact.id, "set_noisy": noisy.id}
    yield {"pid": pid, "sid": sid, "ckpt": ckpt, **ids, **truth}
    dispose_all()


def _zip(api: Api, url: str, tmp: Path, **params: Any) -> tuple[Path, dict[str, Any]]:
    with api.client() as c, c.stream("GET", url, params=params) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"] == "application/zip"
        data = b"".join(r.iter_bytes())
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        assert zf.testzip() is None
        names = set(zf.namelist())
        # The layout the official validate_submission.py checks, directory entries included.
        assert "sequences/" in names
        for folder in {n.split("/")[1] for n in names if n.count("/") >= 2}:
            assert {f"sequences/{folder}/", f"sequences/{folder}/predictions/"} <= names
        zf.extractall(tmp)
    return tmp, json.loads((tmp / "manifest.json").read_text())


def test_zip_layout_and_official_metrics(
    api: Api, world: dict[str, Any], synth_root: Path, tmp_path: Path
) -> None:
    cmap = ClassMap.builtin()
    root, manifest = _zip(
        api,
        f"/api/v1/sequences/{world['sid']}/pseudo-labels.zip",
        tmp_path / "a",
        model_version_id=world["mv1"],
    )
    preds = sorted((root / "sequences/00/predictions").glob("*.label"))
    assert [p.stem for p in preds] == [f"{i:06d}" for i in range(6)]  # one per scan
    for p in preds:  # raw uint32, one per point
        scan = synth_root / f"sequences/00/velodyne/{p.stem}.bin"
        assert p.stat().st_size == scan.stat().st_size // 4
    assert sorted(p.stem for p in (root / "sequences/00/votes").glob("*.npy")) == [
        f"{i:06d}" for i in range(5)
    ]
    for name, want in world["votes_exact"].items():
        # The CLI's layout and meaning: (N,) uint8 agreement counts next to the predictions.
        paths = PseudoLabelPaths.of(root, "00", name)
        assert paths.labels.is_file() and paths.confidence.is_file()
        votes = np.load(paths.votes)
        assert votes.dtype == np.uint8 and votes.shape == (len(want),)
        assert np.array_equal(votes, want)
    assert manifest["label_sets"] == [
        {
            "label_set_id": world["set_exact"],
            "model_version_id": world["mv1"],
            "method": "concordance",
            "n_teachers": 3,
            "teachers": None,
            "lambda": 0.1,
            "theta": 0.5,
        }
    ]
    assert manifest["votes"].startswith("uint8 (N,)")
    assert manifest["sequences"][0]["sources"] == {"pseudo": 5, "human": 1, "none": 0}
    assert {f["source"] for f in manifest["frames"] if f["frame"] == "000005"} == {"human"}
    exact = evaluate_folders(synth_root, root, cmap)
    assert exact["accuracy"] == pytest.approx(1.0)
    assert sum(exact["fp"]) == 0 and sum(exact["fn"]) == 0 and sum(exact["tp"]) > 0

    # Default = newest label set (the noisy one): scored like a direct evaluation.
    root, manifest = _zip(
        api, f"/api/v1/sequences/{world['sid']}/pseudo-labels.zip", tmp_path / "b"
    )
    assert {f["model_version_id"] for f in manifest["frames"] if f["source"] == "pseudo"} == {
        world["mv2"]
    }
    got = evaluate_folders(synth_root, root, cmap)
    ev = SegmentationEvaluator(cmap.num_classes, sorted(cmap.ignore))
    local = Sequence(synth_root / "sequences/00")
    for i in range(6):
        gt = local.labels(i)
        assert gt is not None
        pred = world["noisy"].get(f"{i:06d}", gt)
        ev.add(cmap.to_train(pred), cmap.to_train(gt))
    assert got["miou"] == pytest.approx(ev.iou().miou)
    assert got["miou"] < exact["miou"] and got["accuracy"] < 0.9

    # min_confidence: every low-confidence (wrong) point becomes 0, the rest stay right.
    root, manifest = _zip(
        api,
        f"/api/v1/sequences/{world['sid']}/pseudo-labels.zip",
        tmp_path / "c",
        min_confidence=0.5,
        include_labeled="false",
    )
    assert manifest["min_confidence"] == 0.5
    for name, gt in world["gt"].items():
        pred = np.fromfile(root / f"sequences/00/predictions/{name}.label", dtype=np.uint32)
        keep = world["conf"][name] >= 0.5
        assert np.array_equal(pred[keep], gt[keep]) and not pred[~keep].any()
        conf = np.load(root / f"sequences/00/confidence/{name}.npy")
        assert np.array_equal(conf, world["conf"][name])
    assert not np.fromfile(root / "sequences/00/predictions/000005.label", np.uint32).any()


def test_project_zip(api: Api, world: dict[str, Any], tmp_path: Path) -> None:
    root, manifest = _zip(
        api,
        f"/api/v1/projects/{world['pid']}/pseudo-labels.zip",
        tmp_path,
        label_set_id=world["set_exact"],
    )
    assert [s["folder"] for s in manifest["sequences"]] == ["00"]
    assert len(list((root / "sequences/00/predictions").iterdir())) == 6


def test_single_frame_downloads(api: Api, world: dict[str, Any]) -> None:
    base = f"/api/v1/sequences/{world['sid']}/frames/1"
    with api.client() as c:
        lab = c.get(f"{base}/pseudo-label")
        assert lab.status_code == 200 and lab.headers["content-type"] == "application/octet-stream"
        assert np.array_equal(np.frombuffer(lab.content, "<u4"), world["noisy"]["000001"])
        exact = c.get(f"{base}/pseudo-label", params={"model_version_id": world["mv1"]})
        assert np.array_equal(np.frombuffer(exact.content, "<u4"), world["gt"]["000001"])
        cut = c.get(f"{base}/pseudo-label", params={"min_confidence": 0.5}).content
        keep = world["conf"]["000001"] >= 0.5
        assert np.array_equal(
            np.frombuffer(cut, "<u4"), np.where(keep, world["noisy"]["000001"], 0)
        )
        conf = np.load(io.BytesIO(c.get(f"{base}/confidence").content))
        assert conf.dtype == np.float32 and np.array_equal(conf, world["conf"]["000001"])
        votes = np.load(io.BytesIO(c.get(f"{base}/votes").content))
        assert votes.dtype == np.uint8 and votes.shape == (len(conf),)
        assert np.array_equal(votes, world["votes"]["000001"])
        exact_votes = c.get(f"{base}/votes", params={"model_version_id": world["mv1"]})
        assert np.array_equal(
            np.load(io.BytesIO(exact_votes.content)), world["votes_exact"]["000001"]
        )
        missing = f"/api/v1/sequences/{world['sid']}/frames/5/pseudo-label"
        assert_problem(c.get(missing), 404, mentions="pseudo label")
        assert_problem(c.get(f"{base}/pseudo-label", params={"model_version_id": 999999}), 404)
        assert_problem(
            c.get(f"{base}/pseudo-label", params={"min_confidence": 2}),
            422,
            mentions="min_confidence",
        )
        sets = c.get(f"/api/v1/projects/{world['pid']}/label-sets").json()
        assert [(s["id"], s["frame_count"], s["complete"]) for s in sets] == [
            (world["set_exact"], 5, True),  # written by no job: whole
            (world["set_noisy"], 5, True),
        ]


def test_models_and_checkpoints(api: Api, world: dict[str, Any]) -> None:
    with api.client() as c:
        models = c.get(f"/api/v1/projects/{world['pid']}/models").json()
        assert [(m["role"], m["metrics"]["miou"], m["has_checkpoint"]) for m in models] == [
            ("teacher", 0.5, True),
            ("student", 0.4, False),
        ]
        promoted = c.get(
            f"/api/v1/projects/{world['pid']}/models", params={"promoted": "true"}
        ).json()
        assert [m["id"] for m in promoted] == [world["mv2"]]
        ck = c.get(f"/api/v1/models/{world['mv1']}/checkpoint")
        assert ck.status_code == 200 and ck.content == world["ckpt"]
        assert_problem(
            c.get(f"/api/v1/models/{world['mv2']}/checkpoint"), 404, mentions="checkpoint"
        )
        assert_problem(c.get("/api/v1/models/424242"), 404)
    other = api.create_project("labels-other")
    with api.client(api.key("admin", other)) as c:  # another project's admin sees none of it
        assert_problem(c.get(f"/api/v1/models/{world['mv1']}/checkpoint"), 404)
        assert_problem(c.get(f"/api/v1/sequences/{world['sid']}/pseudo-labels.zip"), 404)
    with api.client(api.key("annotator", world["pid"])) as c:
        assert_problem(c.get(f"/api/v1/models/{world['mv1']}"), 403)
        assert c.get(f"/api/v1/sequences/{world['sid']}/frames/0/pseudo-label").status_code == 200


def test_label_set_rows_are_idempotent(api: Api, world: dict[str, Any]) -> None:
    with session_scope(api.server.database_url) as s:
        n = s.query(SequenceRow).filter(SequenceRow.id == world["sid"]).count()
        rows = s.query(LabelSetFrame).filter(LabelSetFrame.label_set_id == world["set_noisy"]).all()
        names = {
            f.id: f.name for f in s.query(FrameRow).filter(FrameRow.sequence_id == world["sid"])
        }
    assert n == 1 and len(rows) == 5
    assert all(r.coverage is not None and 0.0 < r.coverage < 1.0 for r in rows)
    for r in rows:  # disagreement = share of points where not all 3 teachers voted k*
        share = float((world["votes"][names[r.frame_id]] < 3).mean())
        assert r.disagreement == pytest.approx(share) and 0.0 < share < 1.0


def test_write_label_set_frame_rejects_bad_votes(api: Api, world: dict[str, Any]) -> None:
    with session_scope(api.server.database_url) as s:
        f = s.query(FrameRow).filter(FrameRow.sequence_id == world["sid"]).first()
        assert f is not None
        n = f.point_count
        lab = np.zeros(n, np.uint32)
        store = BlobStore(api.server.storage_dir)
        bad: list[tuple[Any, int | None, str]] = [
            (np.zeros((3, n), np.uint32), 3, "agreement counts"),  # per-teacher ids: old layout
            (np.ones(n, np.uint8), None, "n_teachers"),
            (np.full(n, 4, np.uint8), 3, "0..3"),
            (np.full(n, 1.0), 3, "integer"),
        ]
        for votes, t, msg in bad:
            with pytest.raises(ValueError, match=msg):
                write_label_set_frame(
                    s, store, world["set_noisy"], f.id, lab, None, votes, n_teachers=t
                )
        s.rollback()
