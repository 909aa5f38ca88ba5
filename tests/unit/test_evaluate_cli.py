"""``concord evaluate``: table, --json, sequences, errors as one stderr line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import cli
from models.classmap import ClassMap
from models.formats.semantickitti import write_label

CM = ClassMap.builtin("semantic-kitti")
RUNNER = CliRunner()


def _dataset(tmp_path: Path) -> tuple[Path, Path, np.ndarray, np.ndarray]:
    """Two sequences x 2 frames; predictions right except for a known set of points."""
    data, pred = tmp_path / "data", tmp_path / "pred"
    gts, preds = [], []
    raw_gt = np.array([10, 10, 40, 40, 40, 48, 50, 70, 252, 0], dtype=np.uint32)
    raw_pr = np.array([10, 18, 40, 40, 48, 48, 50, 70, 10, 40], dtype=np.uint32)
    for seq in ("00", "08"):
        for frame in range(2):
            inst = np.uint32(frame + 1) << np.uint32(16)  # instance bits must be dropped
            write_label(data / "sequences" / seq / "labels" / f"{frame:06d}.label", raw_gt | inst)
            write_label(pred / "sequences" / seq / "predictions" / f"{frame:06d}.label", raw_pr)
            gts.append(CM.to_train(raw_gt))
            preds.append(CM.to_train(raw_pr))
    return data, pred, np.concatenate(preds), np.concatenate(gts)


def _official(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, float, float]:
    K = CM.num_classes
    conf = np.zeros((K, K), dtype=np.int64)
    np.add.at(conf, (pred, gt), 1)
    conf[:, 0] = 0
    tp = np.diag(conf)
    fp, fn = conf.sum(1) - tp, conf.sum(0) - tp
    per = tp / (tp + fp + fn + 1e-15)
    return per, float(per[1:].mean()), float(tp.sum() / (tp[1:].sum() + fp[1:].sum() + 1e-15))


def test_json_output_matches_official_numbers(tmp_path):
    data, pred, p, g = _dataset(tmp_path)
    res = RUNNER.invoke(cli, ["evaluate", str(data), str(pred), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    per, miou, acc = _official(p, g)
    assert out["miou"] == pytest.approx(miou, abs=1e-12)
    assert out["accuracy"] == pytest.approx(acc, abs=1e-12)
    assert out["iou"]["car"] == pytest.approx(per[1])
    assert out["sequences"] == ["00", "08"] and out["scans"] == 4 and out["points"] == 40
    assert out["class_map"] == "semantic-kitti"
    # car: 2 right + moving-car predicted car per frame; one car predicted truck
    assert out["iou"]["car"] == pytest.approx(8 / 12)


def test_table_output_and_sequence_selection(tmp_path):
    data, pred, p, g = _dataset(tmp_path)
    res = RUNNER.invoke(cli, ["evaluate", str(data), str(pred), "--sequences", "8"])
    assert res.exit_code == 0, res.output
    _, miou, _ = _official(p[20:], g[20:])
    assert "sequences: 08" in res.stdout
    assert f"mIoU      {miou:.3f}" in res.stdout
    assert any(line.split()[1:2] == ["road"] for line in res.stdout.splitlines())
    assert "unlabeled" not in res.stdout


def test_custom_class_map_file(tmp_path):
    data, pred, _, _ = _dataset(tmp_path)
    path = tmp_path / "map.yaml"
    path.write_text(CM.to_yaml(), "utf-8")
    res = RUNNER.invoke(cli, ["evaluate", str(data), str(pred), "--json", "--class-map", str(path)])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["class_map"] == "map"


def test_only_predicted_frames(tmp_path):
    data, pred, _, _ = _dataset(tmp_path)
    (pred / "sequences" / "08" / "predictions" / "000001.label").unlink()
    res = RUNNER.invoke(cli, ["evaluate", str(data), str(pred)])
    assert res.exit_code == 2
    assert "1 prediction files but 2 label files" in res.stderr
    assert "(--only-predicted evaluates just the predicted frames)" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    res = RUNNER.invoke(cli, ["evaluate", str(data), str(pred), "--only-predicted", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["scans"] == 3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["{tmp}/missing", "{pred}"], "missing: folder not found"),
        (["{data}", "{tmp}/missing"], "missing: folder not found"),
        (["{data}", "{pred}", "--sequences", "03"], "sequences/03/labels: folder not found"),
        (["{data}", "{pred}", "--sequences", ","], "--sequences"),
        (["{data}", "{pred}", "--class-map", "{tmp}/nomap.yaml"], "nomap.yaml: cannot read"),
    ],
)
def test_errors_are_one_line(tmp_path, args, message):
    data, pred, _, _ = _dataset(tmp_path)
    argv = [a.format(tmp=tmp_path, data=data, pred=pred) for a in args]
    res = RUNNER.invoke(cli, ["evaluate", *argv])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0]


def test_point_count_mismatch_through_the_real_command(tmp_path):
    data, pred, _, _ = _dataset(tmp_path)
    write_label(pred / "sequences" / "00" / "predictions" / "000001.label", np.zeros(9, np.uint32))
    cmd = [sys.executable, "-c", "from app.cli import main; main()"]
    proc = subprocess.run(
        [*cmd, "evaluate", str(data), str(pred)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1
    assert "000001.label: 9 predictions but 10 labels" in err[0]


def test_thetas_table_and_json(tmp_path):
    data, pred, _, _ = _dataset(tmp_path)
    for seq in ("00", "08"):
        for frame in range(2):
            path = pred / "sequences" / seq / "confidence" / f"{frame:06d}.npy"
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, np.linspace(0, 1, 10, dtype=np.float32))
    res = RUNNER.invoke(cli, ["evaluate", str(data), str(pred), "--thetas", "0,0.5,1.5", "--json"])
    assert res.exit_code == 0, res.output
    pc = json.loads(res.stdout)["precision_coverage"]
    # per frame 9 points have valid gt (the last is unlabeled); no prediction is ignored
    assert pc["kept"] == [36, 16, 0] and pc["precision"][2] is None  # c >= 0.5: 5 of 10, 1 ignored
    assert pc["coverage"][0] == pytest.approx(1.0)
    res = RUNNER.invoke(cli, ["evaluate", str(data), str(pred), "--thetas", "0.5"])
    assert res.exit_code == 0 and " 0.500" in res.stdout and "coverage" in res.stdout
    res = RUNNER.invoke(cli, ["evaluate", str(data), str(pred), "--thetas", "x"])
    assert res.exit_code == 2 and res.stderr.startswith("error: --thetas")
