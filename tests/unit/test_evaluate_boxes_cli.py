"""``concord evaluate-boxes``: JSON and tables of detection AP, errors as one stderr line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from app.cli import cli
from models.formats.boxes import Box3D, write_boxes

RUNNER = CliRunner()
FRAMES = 41  # KITTI's R40 reaches 1 from 41 boxes on


def _car(x: float, score: float = 1.0) -> Box3D:
    return Box3D("Car", (x, 2.0, -0.8), (4.0, 1.8, 1.5), 0.3, score=score, occluded=0)


def _dataset(tmp_path: Path) -> tuple[Path, Path]:
    """Sequence 00: a car per frame, found; sequence 08: a car and a pedestrian, the car
    found 0.8 m off (a BEV IoU of 0.54: no KITTI match, an Argoverse TP from 1 m)."""
    data, pred = tmp_path / "data", tmp_path / "pred"
    for f in range(FRAMES):
        name = f"{f:06d}.txt"
        write_boxes(data / "sequences" / "00" / "boxes" / name, [_car(10.0)])
        write_boxes(pred / "sequences" / "00" / "boxes" / name, [_car(10.0, 1 - f / 100)])
        ped = Box3D("Pedestrian", (6.0, -2.0, -0.9), (0.6, 0.6, 1.7), 0.0, occluded=0)
        write_boxes(data / "sequences" / "08" / "boxes" / name, [_car(12.0), ped])
        write_boxes(pred / "sequences" / "08" / "boxes" / name, [_car(12.8, 1 - f / 100)])
    return data, pred


def test_json_reports_both_metrics(tmp_path: Path) -> None:
    data, pred = _dataset(tmp_path)
    res = RUNNER.invoke(cli, ["evaluate-boxes", str(data), str(pred), "--json", "--sequences", "0"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["sequences"] == ["00"] and out["frames"] == FRAMES
    assert out["kitti"]["3d"]["Car"]["easy"] == pytest.approx(1.0)
    assert out["kitti"]["3d"]["Truck"]["easy"] is None
    assert out["argoverse"]["ap"]["Car"] == pytest.approx(1.0, abs=1e-9)
    both = json.loads(RUNNER.invoke(cli, ["evaluate-boxes", str(data), str(pred), "--json"]).stdout)
    assert both["sequences"] == ["00", "08"] and both["frames"] == 2 * FRAMES
    assert both["kitti"]["bev"]["Pedestrian"]["easy"] == 0.0
    # sequence 08's cars are no KITTI match: half the cars are missed, the rest first
    assert both["kitti"]["bev"]["Car"]["easy"] < 0.6
    ap_t = both["argoverse"]["ap_by_threshold"]["Car"]
    assert ap_t["0.5"] < 0.6 and ap_t["1"] == pytest.approx(1.0, abs=1e-9)


def test_table_and_options(tmp_path: Path) -> None:
    data, pred = _dataset(tmp_path)
    res = RUNNER.invoke(
        cli, ["evaluate-boxes", str(data), str(pred), "--classes", "Car", "--max-range", "11"]
    )
    assert res.exit_code == 0, res.output
    assert "KITTI AP_R40 (IoU >= Car 0.7)" in res.stdout
    assert "Argoverse 2 AP (centre distance 0.5 / 1 / 2 / 4 m)" in res.stdout
    assert "max range: 11 m" in res.stdout
    assert "Pedestrian" not in res.stdout
    car = next(ln for ln in res.stdout.splitlines() if ln.startswith("Car"))
    assert car.split()[1] == str(FRAMES)  # only sequence 00's cars are nearer than 11 m


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["{data}", "{tmp}/missing"], "missing: folder not found"),
        (["{data}", "{pred}", "--sequences", "03"], "sequences/03/boxes: folder not found"),
        (["{data}", "{pred}", "--classes", "Bus"], "--classes: choose from"),
        (["{data}", "{pred}", "--max-range", "-1"], "--max-range"),
    ],
)
def test_errors_are_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    data, pred = _dataset(tmp_path)
    argv = [a.format(tmp=tmp_path, data=data, pred=pred) for a in args]
    res = RUNNER.invoke(cli, ["evaluate-boxes", *argv])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0]


def test_missing_frames_need_only_predicted(tmp_path: Path) -> None:
    data, pred = _dataset(tmp_path)
    (pred / "sequences" / "08" / "boxes" / "000003.txt").unlink()
    res = RUNNER.invoke(cli, ["evaluate-boxes", str(data), str(pred)])
    assert res.exit_code == 2
    assert "40 box files but 41 ground-truth box files" in res.stderr
    assert "(--only-predicted evaluates just the predicted frames)" in res.stderr
    res = RUNNER.invoke(cli, ["evaluate-boxes", str(data), str(pred), "--only-predicted", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["frames"] == 2 * FRAMES - 1


def test_bad_box_file_through_the_real_command(tmp_path: Path) -> None:
    data, pred = _dataset(tmp_path)
    bad = pred / "sequences" / "08" / "boxes" / "000002.txt"
    bad.write_text(_car(3.0).to_line() + "\n" + "Car 0 0 0.1 -1 -1 -1 -1 1.5 1.8\n")
    cmd = [sys.executable, "-c", "from app.cli import main; main()"]
    proc = subprocess.run(
        [*cmd, "evaluate-boxes", str(data), str(pred)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1
    assert err[0].endswith("08/boxes/000002.txt: line 2: expected 17 or 20 fields, got 10")
