"""``concord inspect``: summaries (pure) and the CLI's text, --json and exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import cli
from models.formats.pointfile import write_pcd, write_ply
from models.formats.semantickitti import write_label
from models.inspection import inspect_path, pose_steps, summarize_sequence
from tests.support.lidar import make_sequence

runner = CliRunner()


@pytest.fixture()
def dataset(tmp_path: Path) -> Path:
    make_sequence(tmp_path / "sequences" / "00", frames=5, points=40)
    make_sequence(tmp_path / "sequences" / "01", frames=3, points=24, labeled=False)
    return tmp_path


def test_sequence_summary_numbers(dataset: Path) -> None:
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[1, :3, 3] = [3, 4, 0]
    poses[2, :3, 3] = [3, 4, 2]
    assert pose_steps(poses).tolist() == [5.0, 2.0]
    s = summarize_sequence(dataset / "sequences" / "00")
    assert s.frames == 5 and s.labeled_frames == 5 and s.total_points == 200
    assert s.points_per_frame is not None
    assert (s.points_per_frame.min, s.points_per_frame.median, s.points_per_frame.max) == (
        40,
        40,
        40,
    )
    # make_sequence moves (1.2, 0.3, 0.02) m per frame
    step = float(np.linalg.norm([1.2, 0.3, 0.02]))
    assert s.pose_step_m is not None
    assert s.pose_step_m.min == pytest.approx(step, abs=1e-6)
    assert s.pose_step_m.max == pytest.approx(step, abs=1e-6)
    assert s.duration_s == pytest.approx(0.4)
    names = {c.name: c.points for c in s.classes}
    assert names == {"road": 100, "building": 100}
    assert {c.raw_id: c.train_id for c in s.classes} == {40: 9, 50: 13}
    assert s.problems == []


def test_inspect_text_output(dataset: Path) -> None:
    res = runner.invoke(cli, ["inspect", str(dataset)])
    assert res.exit_code == 0, res.output
    out = res.stdout
    assert out.startswith(f"dataset {dataset}")
    assert "sequence 00" in out and "sequence 01" in out
    assert "frames            5  (labeled 5)" in out
    assert "frames            3  (labeled 0)" in out
    assert "min 40  median 40  max 40" in out
    assert "road" in out and "building" in out
    assert "pose step (m)     min 1.237" in out
    assert "OK: no validation problems" in out


def test_inspect_json_output(dataset: Path) -> None:
    res = runner.invoke(cli, ["inspect", str(dataset), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["kind"] == "dataset" and doc["ok"] is True and doc["problem_count"] == 0
    assert doc["class_map"] == "semantic-kitti"
    s00, s01 = doc["sequences"]
    assert s00["name"] == "00" and s00["frames"] == 5 and s00["labeled_frames"] == 5
    assert s00["points_per_frame"] == {"min": 40.0, "median": 40.0, "max": 40.0, "mean": 40.0}
    assert set(s00["pose_step_m"]) == {"min", "median", "max", "mean"}
    assert {c["name"] for c in s00["classes"]} == {"road", "building"}
    assert s01["labeled_frames"] == 0 and s01["classes"] == []
    assert s01["notes"] and "labels" in s01["notes"][0]


def test_inspect_one_sequence_folder_and_class_map(dataset: Path) -> None:
    res = runner.invoke(
        cli,
        [
            "inspect",
            str(dataset / "sequences" / "00"),
            "--json",
            "--class-map",
            "semantic-kitti-all",
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["kind"] == "sequence" and len(doc["sequences"]) == 1
    assert doc["class_map"] == "semantic-kitti-all"


@pytest.mark.parametrize("suffix", ["pcd", "ply", "bin"])
def test_inspect_single_scan(dataset: Path, suffix: str) -> None:
    pts = np.array([[1, 2, 3, 0.5], [-1, 0, 2, 0.1], [4, -2, 0, 0.9]], np.float32)
    labels = np.array([40, 40, 10 | (2 << 16)], np.uint32)
    if suffix == "pcd":
        path = dataset / "scan.pcd"
        write_pcd(path, pts, labels)
    elif suffix == "ply":
        path = dataset / "scan.ply"
        write_ply(path, pts, labels)
    else:
        path = dataset / "sequences" / "00" / "velodyne" / "000000.bin"
        pts, labels = np.fromfile(path, np.float32).reshape(-1, 4), None
    res = runner.invoke(cli, ["inspect", str(path), "--json"])
    assert res.exit_code == 0, res.output
    scan = json.loads(res.stdout)["scan"]
    assert scan["format"] == suffix and scan["points"] == len(pts)
    np.testing.assert_allclose(scan["bounds_min"], pts[:, :3].min(0), rtol=1e-6)
    np.testing.assert_allclose(scan["bounds_max"], pts[:, :3].max(0), rtol=1e-6)
    if suffix != "bin":
        assert {c["name"]: c["points"] for c in scan["classes"]} == {"road": 2, "car": 1}
    text = runner.invoke(cli, ["inspect", str(path)])
    assert text.exit_code == 0 and text.stdout.startswith(f"scan {path}")
    assert f"points            {len(pts)}  (labeled)" in text.stdout


def test_inspect_broken_input_exits_nonzero_and_prints_problems(dataset: Path) -> None:
    root = dataset / "sequences" / "00"
    write_label(root / "labels" / "000003.label", np.zeros(39, np.uint32))
    (root / "times.txt").write_text("0.0\n")
    res = runner.invoke(cli, ["inspect", str(dataset)])
    assert res.exit_code == 1
    assert (
        f"[label-count] {root / 'labels' / '000003.label'}: 39 labels for 40 points" in res.stdout
    )
    assert f"[times-count] {root / 'times.txt'}: 1 times for 5 scans" in res.stdout
    assert "FAILED: 2 validation problem(s)" in res.stdout
    assert "error: 2 validation problem(s)" in res.stderr
    doc = json.loads(runner.invoke(cli, ["inspect", str(dataset), "--json"]).stdout)
    assert doc["ok"] is False
    assert {p["code"] for p in doc["sequences"][0]["problems"]} == {"label-count", "times-count"}


def test_inspect_unusable_path_is_one_line_error(tmp_path: Path) -> None:
    res = runner.invoke(cli, ["inspect", str(tmp_path / "nope")])
    assert res.exit_code == 2
    assert res.stderr.strip() == f"error: {tmp_path / 'nope'}: no such file or directory"
    (tmp_path / "notes.txt").write_text("hi")
    res = runner.invoke(cli, ["inspect", str(tmp_path / "notes.txt")])
    assert res.exit_code == 2 and "not a scan file" in res.stderr
    res = runner.invoke(cli, ["inspect", str(tmp_path), "--class-map", str(tmp_path / "x.yaml")])
    assert res.exit_code == 2 and "x.yaml: cannot read class map" in res.stderr


def test_inspect_problems_via_installed_command(tmp_path: Path) -> None:
    root = make_sequence(tmp_path / "00", frames=2, points=8).root
    (root / "velodyne" / "000001.bin").write_bytes(b"\x00" * 17)
    exe = Path(sys.executable).parent / "concord"
    proc = subprocess.run([str(exe), "inspect", str(root)], capture_output=True, text=True)
    assert proc.returncode == 1
    assert "[scan-size]" in proc.stdout and "000001.bin" in proc.stdout
    assert proc.stderr.startswith("error: 1 validation problem(s)")


def test_inspect_path_is_pure(dataset: Path) -> None:
    result = inspect_path(dataset)
    assert result.ok and result.kind == "dataset" and len(result.sequences) == 2
    json.dumps(result.to_dict())  # JSON-ready


def test_inspect_velodyne_folder_means_its_sequence(dataset: Path) -> None:
    result = inspect_path(dataset / "sequences" / "00" / "velodyne")
    assert result.kind == "sequence"
    assert [s.name for s in result.sequences] == ["00"]
