"""CLI: train-teachers -> pseudo-label -> train-student -> predict on a tiny dataset folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import cli
from app.cli.engine import parse_ranges, parse_window
from models.calibration import ConfidenceMap
from models.checkpoint import load_checkpoint
from models.classmap import ClassMap
from models.formats.semantickitti import read_label
from tests.unit.engine_data import make_dataset

TINY = """
batch_size: 2
network:
  encoder: {channels: [16, 16], k: 4}
  backbone: {extent: 24, cell_size: 1.5, channels: [16, 16], point_channels: 16, head_channels: 16}
"""


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cli")
    make_dataset(root / "data", sequences=2, frames=5, points=400)
    (root / "tiny.yaml").write_text(TINY)
    return root


def _run(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(cli, list(args))
    return res.exit_code, res.stdout, res.stderr


def _pseudo_label(data: Path, run: Path, out: Path, *options: str) -> tuple[int, str, str]:
    return _run(
        "pseudo-label",
        str(data),
        "--teachers",
        str(run),
        "--out",
        str(out),
        *options,
        "--device",
        "cpu",
    )


@pytest.mark.slow
def test_full_chain(workdir: Path) -> None:
    d, run, pl, st, pred = (workdir / n for n in ("data", "run", "pl", "st", "pred"))
    code, out, err = _run(
        "train-teachers",
        str(d),
        "--ranges",
        "1,2",
        "--labeled-fraction",
        "0.4",
        "--epochs",
        "1",
        "--out",
        str(run),
        "--config",
        str(workdir / "tiny.yaml"),
        "--val",
        str(d),
        "--device",
        "cpu",
    )
    assert code == 0, err
    assert "warning: classes absent" in err and "person" in err
    meta = json.loads((run / "run.json").read_text())
    assert [t["window"] for t in meta["teachers"]] == ["-1:1", "-2:2"]
    assert all(t["val_miou"] is not None for t in meta["teachers"])
    assert meta["split"]["labeled"] and (run / "teacher-p2-f2.pt").is_file()

    code, out, err = _pseudo_label(d, run, pl, "--lambda", "0.1", "--theta", "0.2")
    assert code == 0, err
    man = json.loads((pl / "manifest.json").read_text())
    assert man["counts"]["frames"] == 6  # 5 frames x 2 sequences, first 2 of each labeled
    assert sorted(man["frames"]["00"]) == [2, 3, 4]
    # theta 0 keeps every point: the warning names the classes no point was labeled as
    code, out, err = _pseudo_label(d, run, workdir / "pl-all", "--theta", "0")
    every = json.loads((workdir / "pl-all" / "manifest.json").read_text())
    assert code == 0 and every["coverage"] == 1.0
    none = [k for k, n in every["class_points"].items() if n == 0]
    assert none and f"warning: no pseudo-labeled points of: {', '.join(none)}" in err
    # a theta that keeps nothing says so, and how to choose one
    code, out, err = _pseudo_label(d, run, workdir / "pl-none", "--lambda", "0", "--theta", "1")
    assert code == 0 and "coverage 0.000" in out
    assert "warning: theta 1 kept no point" in err and "--target-precision" in err
    lab = read_label(pl / "sequences" / "00" / "predictions" / "000002.label")
    assert lab.shape == (400,) and lab.dtype == np.uint32

    code, out, err = _pseudo_label(
        d, run, workdir / "pl-ens", "--method", "ensemble", "--views", "2"
    )
    assert code == 0, err
    ens = json.loads((workdir / "pl-ens" / "manifest.json").read_text())
    assert ens["method"] == "ensemble"
    assert [t["views"] for t in ens["teachers"]] == [2, 2]  # test-time augmentation recorded

    # theta from a precision target on labeled frames the teachers were not trained on
    pl_target = workdir / "pl-target"
    code, out, err = _pseudo_label(d, run, pl_target, "--target-precision", "0.3", "--val", str(d))
    assert code == 0, err
    tgt = json.loads((workdir / "pl-target" / "manifest.json").read_text())
    choice = tgt["theta_choice"]
    assert tgt["theta"] == choice["theta"] and choice["target_precision"] == 0.3
    assert choice["frames"] == 6  # frames 2-4 of both sequences; 0-1 trained the teachers
    assert f"theta {choice['theta']:g} chosen on 6 validation frames" in out
    # c is calibrated on the same frames: the manifest keeps the map, every written c went
    # through it (so only the map's levels occur), and theta is in the mapped unit
    cmap = ConfidenceMap.from_dict(choice["confidence_map"])
    assert tgt["confidence_map"] == choice["confidence_map"]
    written = np.load(pl_target / "sequences" / "00" / "confidence" / "000002.npy")
    assert written.min() >= cmap.y.min() - 1e-6 and written.max() <= cmap.y.max() + 1e-6
    raw = np.load(pl / "sequences" / "00" / "confidence" / "000002.npy")
    # two inference runs differ in the last bits, and the map is steep near 0
    np.testing.assert_allclose(written, cmap(raw), atol=1e-4)

    code, out, err = _run(
        "train-student",
        str(d),
        "--pseudo-labels",
        str(pl),
        "--window",
        "-1:0",
        "--epochs",
        "1",
        "--out",
        str(st),
        "--config",
        str(workdir / "tiny.yaml"),
        "--device",
        "cpu",
    )
    assert code == 0, err
    assert "10 frames" in out and (st / "student.pt").is_file()

    # the next round's student warm-starts from this one
    st2 = workdir / "st2"
    code, out, err = _run(
        "train-student",
        str(d),
        "--pseudo-labels",
        str(pl),
        "--init",
        str(st / "student.pt"),
        "--epochs",
        "1",
        "--out",
        str(st2),
        "--config",
        str(workdir / "tiny.yaml"),
        "--device",
        "cpu",
    )
    assert code == 0, err
    warm = load_checkpoint(st2 / "student.pt")
    assert warm.metrics["init"] == {"window": "-1:0", "epochs": 1}
    assert warm.split["init"] == str(st / "student.pt")

    code, out, err = _run(
        "predict", "--model", str(st / "student.pt"), str(d), "--out", str(pred), "--device", "cpu"
    )
    assert code == 0, err
    files = sorted((pred / "sequences" / "01" / "predictions").glob("*.label"))
    assert len(files) == 5
    raw = read_label(files[0])
    assert set(np.unique(raw).tolist()) <= set(ClassMap.builtin().learning_map) and 0 not in raw

    scan = d / "sequences" / "00" / "velodyne" / "000001.bin"
    code, out, err = _run(
        "predict",
        "--model",
        str(st / "student.pt"),
        str(scan),
        "--out",
        str(workdir / "one"),
        "--device",
        "cpu",
    )
    assert code == 0, err
    assert read_label(workdir / "one" / "predictions" / "000001.label").shape == (400,)


def test_errors_are_one_line(workdir: Path) -> None:
    d = workdir / "data"
    pl = ("pseudo-label", str(d), "--teachers", str(workdir))
    cases = [
        ("pseudo-label", str(d), "--teachers", str(workdir / "nope"), "--out", str(workdir / "x")),
        ("train-teachers", str(d), "--ranges", "1,x", "--out", str(workdir / "y")),
        ("train-teachers", str(workdir / "empty"), "--out", str(workdir / "y")),
        (
            "train-teachers",
            str(d),
            "--config",
            str(workdir / "bad.yaml"),
            "--out",
            str(workdir / "y"),
        ),
        ("train-student", str(d), "--pseudo-labels", str(workdir), "--out", str(workdir / "z")),
        (
            "train-student",
            str(d),
            "--pseudo-labels",
            str(workdir),
            "--init",
            "nope.pt",
            "--out",
            str(workdir / "z"),
        ),
        (
            "train-student",
            str(d),
            "--pseudo-labels",
            str(workdir),
            "--window",
            "-1:2",
            "--out",
            str(workdir / "z"),
        ),
        ("predict", "--model", str(workdir / "tiny.yaml"), str(d), "--out", str(workdir / "p")),
        ("pseudo-label", str(d), "--teachers", str(workdir), "--method", "vote", "--out", "q"),
        (*pl, "--target-precision", "0.9", "--out", "q"),  # no --val
        (*pl, "--target-precision", "0.9", "--theta", "0.5", "--val", str(d), "--out", "q"),
        # the parser's own errors are one line too
        ("pseudo-label", str(d), "--teachers", str(workdir), "--views", "0", "--out", "q"),
        ("pseudo-label", str(d), "--out", "q"),
        ("no-such-command",),
    ]
    (workdir / "empty").mkdir(exist_ok=True)
    (workdir / "bad.yaml").write_text("class_weighting: inverse\n")
    for args in cases:
        code, out, err = _run(*args)
        assert code == 2, (args, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (args, err)
    assert not (workdir / "y").exists() and not (workdir / "z").exists()
    err = _run("train-teachers", str(d), "--config", str(workdir / "bad.yaml"), "--out", "y")[2]
    assert "bad.yaml: invalid training config: class_weighting: Input should be" in err


def test_parsers() -> None:
    assert parse_ranges("1,2,3") == [1, 2, 3]
    assert parse_window("-3:0") == (3, 0) and parse_window("0:0") == (0, 0)
    for bad in ("1,1", "-1", ""):
        with pytest.raises(ValueError):
            parse_ranges(bad)
    for bad in ("1:0", "-1", "a:b", "-1:-1"):
        with pytest.raises(ValueError):
            parse_window(bad)
