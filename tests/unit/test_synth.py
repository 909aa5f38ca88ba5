"""The synthetic LiDAR world: determinism, SemanticKITTI validity, label/box consistency,
the ray caster against brute force and closed-form hits, and ``concord synth``."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from app.cli import cli
from models.classmap import ClassMap
from models.formats.boxes import points_in_box, read_boxes
from models.formats.semantickitti import read_bin, read_label, read_tr, split_label
from models.sequence import Sequence
from models.synth import SynthConfig, generate_dataset, generate_sequence
from models.synth import classes as cl
from models.synth.generate import Renderer, rng_stream
from models.synth.ground import GroundMap
from models.synth.lidar import Lidar, mount_rotation
from models.synth.primitives import BOX, CYLINDER, ELLIPSOID, Primitives, intersect
from models.synth.scene import build_scene
from models.synth.street import StreetFrame
from models.validation import examine_sequence

TINY = SynthConfig(beams=16, columns=256)
CAR_IDS = {cl.CAR, cl.MOVING_ID[cl.CAR]}


def tree_digest(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root``."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# ---------------------------------------------------------------------------- determinism
def test_same_seed_gives_byte_identical_dataset(tmp_path: Path) -> None:
    generate_dataset(tmp_path / "a", sequences=2, frames=4, seed=7, config=TINY)
    generate_dataset(tmp_path / "b", sequences=2, frames=4, seed=7, config=TINY)
    a, b = tree_digest(tmp_path / "a"), tree_digest(tmp_path / "b")
    assert len(a) == 1 + 2 * (4 * 3 + 3)  # synth.json; per sequence bin/label/boxes + 3 txt
    assert a == b


def test_other_seed_or_sequence_differs(tmp_path: Path) -> None:
    generate_dataset(tmp_path / "a", sequences=2, frames=2, seed=1, config=TINY)
    generate_dataset(tmp_path / "b", sequences=1, frames=2, seed=2, config=TINY)
    s00 = (tmp_path / "a/sequences/00/velodyne/000000.bin").read_bytes()
    s01 = (tmp_path / "a/sequences/01/velodyne/000000.bin").read_bytes()
    other = (tmp_path / "b/sequences/00/velodyne/000000.bin").read_bytes()
    assert s00 != s01
    assert s00 != other


def test_progress_counts_every_scan(tmp_path: Path) -> None:
    seen: list[tuple[int, int]] = []
    generate_dataset(tmp_path, 2, 3, seed=0, config=TINY, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(i, 6) for i in range(1, 7)]


# ---------------------------------------------------------------------------- layout
def test_output_is_a_valid_semantickitti_sequence(tmp_path: Path) -> None:
    cfg = TINY.model_copy(update={"moving_labels": True})
    generate_dataset(tmp_path, 1, 6, seed=3, config=cfg)
    root = tmp_path / "sequences" / "00"
    report = examine_sequence(root, ClassMap.builtin("semantic-kitti-all"))
    assert report.problems == []
    seq = Sequence(root)
    assert len(seq) == 6
    assert seq.poses is not None and seq.times is not None
    np.testing.assert_allclose(seq.times, np.arange(6) * 0.1)
    cam = np.loadtxt(root / "poses.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(cam[0], np.eye(4)[:3], atol=1e-12)
    tr = read_tr(root / "calib.txt")
    np.testing.assert_allclose(tr[:3, :3] @ np.array([1.0, 0, 0]), [0, 0, 1])  # x -> cam z
    steps = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1) * cfg.frame_rate
    assert ((steps >= cfg.ego_speed_min - 0.1) & (steps <= cfg.ego_speed_max + 0.1)).all()
    for i in range(len(seq)):
        pts, lab = read_bin(seq.scan_path(i)), read_label(seq.label_path(i))
        assert len(pts) == len(lab) > 500
        assert np.isfinite(pts).all()
        r = np.linalg.norm(pts[:, :3], axis=1)
        assert r.min() >= cfg.min_range - 0.1 and r.max() <= cfg.max_range
        assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1
        assert len(read_boxes(root / "boxes" / f"{i:06d}.txt")) > 0
    assert (tmp_path / "synth.json").is_file()


def test_refuses_to_overwrite_and_leaves_no_temp_folders(tmp_path: Path) -> None:
    generate_dataset(tmp_path, 1, 1, seed=0, config=TINY)
    with pytest.raises(FileExistsError, match="sequences/00"):
        generate_dataset(tmp_path, 1, 1, seed=0, config=TINY)
    with pytest.raises(FileExistsError):
        generate_sequence(tmp_path / "sequences" / "00", 1, 0, config=TINY)
    assert [p.name for p in (tmp_path / "sequences").iterdir()] == ["00"]


def test_failed_generation_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = Renderer.render

    def flaky(self: Renderer, i: int) -> object:
        if self.sequence == 1:
            raise RuntimeError("disk on fire")
        return real(self, i)

    monkeypatch.setattr(Renderer, "render", flaky)
    with pytest.raises(RuntimeError):
        generate_sequence(tmp_path / "07", 2, 0, sequence=1, config=TINY)
    assert list(tmp_path.iterdir()) == []
    # Sequence 00 succeeded, 01 failed: the dataset keeps neither and no synth.json.
    with pytest.raises(RuntimeError):
        generate_dataset(tmp_path / "ds", 2, 2, seed=0, config=TINY)
    assert list((tmp_path / "ds" / "sequences").iterdir()) == []
    assert not (tmp_path / "ds" / "synth.json").exists()


# ---------------------------------------------------------------------------- labels
def _frames(cfg: SynthConfig, seed: int, frames: int) -> tuple[Renderer, list[int]]:
    scene = build_scene(cfg, rng_stream(seed, 0, 0), frames)
    return Renderer(scene, cfg, seed, 0), list(range(frames))


@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_points_inside_car_boxes_are_labeled_that_car(noise: float) -> None:
    cfg = SynthConfig(beams=32, columns=512, range_noise=noise, dropout=0.0, far_dropout=0.0)
    # Range noise can push a neighbouring point across a face; allow 5 sigma at the boundary.
    margin = 5 * noise + 1e-4
    renderer, frames = _frames(cfg, seed=11, frames=3)
    checked = 0
    for i in frames:
        fr = renderer.render(i)
        sem, inst = split_label(fr.labels)
        for box in fr.boxes:
            inside = points_in_box(fr.points[:, :3], box, margin=margin)
            assert (inst[inside] == box.track_id).all(), box
            if box.type == "Car":
                assert np.isin(sem[inside], list(CAR_IDS)).all()
                checked += int(inside.sum())
            # ... and every point of the object lies in its box (up to the boundary).
            mine = inst == box.track_id
            assert points_in_box(fr.points[mine, :3], box, margin=-margin).all(), box
    assert checked > 200
    codes = {b.occluded for i in frames for b in renderer.render(i).boxes}
    assert 0 in codes and codes & {1, 2} and codes <= {0, 1, 2}


def test_moving_objects_get_moving_ids_only_when_asked() -> None:
    ids = {}
    for moving in (False, True):
        cfg = TINY.model_copy(update={"moving_labels": moving, "beams": 32, "columns": 512})
        renderer, _ = _frames(cfg, seed=5, frames=2)
        sem, _inst = split_label(renderer.render(0).labels)
        ids[moving] = set(np.unique(sem).tolist())
    assert max(ids[False]) < 252
    assert cl.MOVING_ID[cl.CAR] in ids[True]
    assert cl.CAR in ids[True]  # parked cars stay static
    ClassMap.builtin("semantic-kitti").to_train(np.array(sorted(ids[True]), dtype=np.uint32))


def test_street_classes_all_appear() -> None:
    cfg = SynthConfig(beams=32, columns=1024)
    renderer, _ = _frames(cfg, seed=2, frames=1)
    sem, _ = split_label(renderer.render(0).labels)
    wanted = {
        cl.ROAD, cl.PARKING, cl.SIDEWALK, cl.BUILDING, cl.LANE_MARKING, cl.TERRAIN,
        cl.VEGETATION, cl.TRUNK, cl.POLE, cl.CAR, cl.PERSON,
    }  # fmt: skip
    assert wanted <= set(np.unique(sem).tolist())


def test_static_objects_stay_put_in_the_world_and_moving_ones_move(tmp_path: Path) -> None:
    cfg = TINY.model_copy(update={"beams": 32, "columns": 512})
    generate_dataset(tmp_path, 1, 5, seed=4, config=cfg)
    seq = Sequence(tmp_path / "sequences" / "00")
    assert seq.poses is not None
    tracks: dict[int, list[np.ndarray]] = {}
    for i in range(len(seq)):
        for b in read_boxes(seq.root / "boxes" / f"{i:06d}.txt"):
            world = seq.poses[i] @ np.array([*b.center, 1.0])
            tracks.setdefault(b.track_id, []).append(world[:3])
    speeds = []
    for centers in tracks.values():
        if len(centers) == len(seq):
            steps = np.linalg.norm(np.diff(np.array(centers), axis=0), axis=1)
            assert np.ptp(steps) < 1e-3  # straight lines at constant speed
            speeds.append(steps.mean() * cfg.frame_rate)
    speeds_arr = np.array(speeds)
    assert (speeds_arr < 1e-4).sum() >= 3  # parked / standing things do not drift
    assert (speeds_arr > 2.0).sum() >= 1  # moving traffic


# ---------------------------------------------------------------------------- ray caster
def _prims(
    rows: list[tuple[int, tuple[float, float, float], tuple[float, float, float], float]],
) -> Primitives:
    n = len(rows)
    return Primitives(
        kind=np.array([r[0] for r in rows], dtype=np.int8),
        center=np.array([r[1] for r in rows], dtype=np.float64),
        half=np.array([r[2] for r in rows], dtype=np.float64),
        yaw=np.array([r[3] for r in rows], dtype=np.float64),
        label=np.arange(1, n + 1, dtype=np.uint32),
        instance=np.zeros(n, dtype=np.uint32),
        reflect=np.full(n, 0.5),
    )


def test_closed_form_hits() -> None:
    prims = _prims(
        [
            (BOX, (10.0, 0.0, 0.0), (1.0, 2.0, 1.0), 0.0),
            (BOX, (0.0, 10.0, 0.0), (1.0, 2.0, 1.0), np.pi / 2),  # yawed: long side faces us
            (CYLINDER, (0.0, -6.0, 0.0), (0.5, 0.5, 2.0), 0.0),
            (ELLIPSOID, (-8.0, 0.0, 0.0), (2.0, 2.0, 1.0), 0.0),
            (CYLINDER, (3.0, 0.0, -3.5), (0.5, 0.5, 0.5), 0.0),  # top cap from above
        ]
    )
    s2 = np.sqrt(0.5)
    dirs = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [-1.0, 0, 0], [s2, 0, -s2]])
    t, cos = intersect(prims, np.arange(5, dtype=np.int64), dirs)
    np.testing.assert_allclose(t, [9.0, 9.0, 5.5, 6.0, 3.0 * np.sqrt(2)], atol=1e-9)
    np.testing.assert_allclose(cos, [1, 1, 1, 1, s2], atol=1e-9)
    miss = intersect(prims, np.array([0], dtype=np.int64), np.array([[0.0, 1.0, 0.0]]))[0]
    assert np.isinf(miss).all()


def test_nearer_shape_occludes_farther() -> None:
    cfg = SynthConfig(beams=8, columns=360, fov_up_deg=2.0, fov_down_deg=-2.0)
    lidar = Lidar(cfg)
    prims = _prims(
        [
            (BOX, (20.0, 0.0, 0.0), (1.0, 3.0, 3.0), 0.0),
            (BOX, (10.0, 0.0, 0.0), (0.5, 0.5, 3.0), 0.0),
        ]
    )
    hits = lidar.cast(prims)
    front = np.abs(np.arctan2(lidar.dirs[:, 1], lidar.dirs[:, 0])) < 0.02
    assert front.any()
    assert (hits.shape[front] == 1).all()
    assert np.isclose(hits.t[front] * np.abs(lidar.dirs[front, 0]), 9.5).all()


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (1.5, -1.0), (-2.0, 0.7)])
def test_culled_cast_equals_brute_force(tilt: tuple[float, float]) -> None:
    cfg = SynthConfig(
        beams=24, columns=360, max_range=60.0, sensor_pitch_deg=tilt[0], sensor_roll_deg=tilt[1]
    )
    lidar = Lidar(cfg)
    scene = build_scene(cfg, rng_stream(9, 0, 0), 2)
    renderer = Renderer(scene, cfg, 9, 0)
    world, _, _ = renderer.world_shapes(0.0)
    ex, ey, eyaw = scene.ego[0]
    n = len(world)
    local = world.moved(np.full((n, 2), [-ex, -ey]), np.zeros(n)).moved(
        np.zeros((n, 2)), np.full(n, -eyaw), dz=-cfg.sensor_height
    )
    near = np.hypot(local.center[:, 0], local.center[:, 1]) < 40
    local = local.take(near)
    hits = lidar.cast(local)
    rays = np.repeat(np.arange(lidar.num_rays), len(local))
    shapes = np.tile(np.arange(len(local), dtype=np.int64), lidar.num_rays)
    t, _ = intersect(local, shapes, lidar.dirs[rays])
    brute = t.reshape(lidar.num_rays, len(local)).min(axis=1)
    brute[brute > cfg.max_range + 30] = np.inf  # the caster may skip shapes beyond range
    keep = np.isfinite(brute) & (brute <= cfg.max_range)
    assert keep.sum() > 500
    np.testing.assert_allclose(hits.t[keep], brute[keep], rtol=0, atol=1e-9)


def test_ground_kerb_step() -> None:
    g = GroundMap(
        region=np.full((100, 100), cl.G_ROAD, dtype=np.uint8),
        x0=0.0,
        y0=-5.0,
        cell=0.1,
        heights=np.array([0.1, 0.0, 0.0, 0.03, 0.12]),
    )
    g.paint(5.0, 10.0, -5.0, 5.0, cl.G_SIDEWALK)  # kerb at x = 5
    down = np.array([[1.0, 0.0, -0.15], [1.0, 0.0, -0.5], [1.0, 0.0, -0.02], [1.0, 0.0, -0.19]])
    dirs = down / np.linalg.norm(down, axis=1, keepdims=True)
    t, code = g.cast(dirs, np.array([0.0, 0.0, 1.0]), 0.0)
    hit = dirs * t[:, None] + [0.0, 0.0, 1.0]
    assert code[0] == cl.G_SIDEWALK and np.isclose(hit[0, 2], 0.12)  # top of the sidewalk
    assert code[1] == cl.G_ROAD and np.isclose(hit[1, 2], 0.0)  # road before the kerb
    assert code[2] == cl.G_TERRAIN  # beyond the map: terrain
    assert (hit[0, 0] >= 5.0) and (hit[1, 0] < 5.0)
    # Crossing road level inside the sidewalk: the ray met the kerb's vertical face.
    assert code[3] == cl.G_SIDEWALK
    assert abs(hit[3, 0] - 5.0) < 0.01 and 0.0 < hit[3, 2] < 0.12


# ---------------------------------------------------------------------------- config & CLI
def test_config_rejects_bad_knobs() -> None:
    with pytest.raises(ValidationError, match="fov_down_deg"):
        SynthConfig(fov_up_deg=-30.0)
    with pytest.raises(ValidationError, match="extra"):
        SynthConfig.model_validate({"beamz": 3})
    with pytest.raises(ValidationError):
        SynthConfig(dropout=1.5)


def test_cli_writes_dataset_and_reports_errors(tmp_path: Path) -> None:
    runner = CliRunner()
    helped = runner.invoke(cli, ["synth", "--help"])
    assert helped.exit_code == 0 and "--class-map" in helped.output and "--set" in helped.output
    out = tmp_path / "ds"
    args = ["synth", str(out), "--sequences", "1", "--frames", "2", "--seed", "1"]
    args += ["--beams", "16", "--columns", "256", "--class-map", "semantic-kitti-all", "--quiet"]
    res = runner.invoke(cli, [*args, "--set", "dropout=0.2"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (out / "sequences" / "00").iterdir()) == [
        "boxes", "calib.txt", "labels", "poses.txt", "times.txt", "velodyne",
    ]  # fmt: skip
    again = runner.invoke(cli, args)
    assert again.exit_code == 2 and "already exists" in again.output
    bad = runner.invoke(cli, ["synth", str(tmp_path / "x"), "--set", "nope=1", "--quiet"])
    assert bad.exit_code == 2 and "nope" in bad.output
    cfg = tmp_path / "knobs.json"
    cfg.write_text('{"beams": 16, "columns": 256, "dropout": 2}')
    bad = runner.invoke(cli, ["synth", str(tmp_path / "y"), "--config", str(cfg), "--quiet"])
    assert bad.exit_code == 2 and "knobs.json" in bad.output and "dropout" in bad.output
    cfg.write_text('{"beams": 16, "columns": 256}')
    ok = runner.invoke(
        cli, ["synth", str(tmp_path / "z"), "--config", str(cfg), "--frames", "1", "--quiet"]
    )
    assert ok.exit_code == 0, ok.output
    assert len(read_bin(tmp_path / "z/sequences/00/velodyne/000000.bin")) > 300


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_things_never_overlap(seed: int) -> None:
    cfg = SynthConfig(beams=16, columns=256)
    scene = build_scene(cfg, rng_stream(seed, 0, 0), 40)
    th = scene.things
    assert len(th) > 50
    # Every thing heads along +-x, so footprints are axis-aligned rectangles.
    assert np.allclose(np.sin(th.yaw), 0.0)
    pairs = np.triu(np.ones((len(th), len(th)), dtype=bool), 1)
    for time in (0.0, 2.0, 3.9):
        xy = th.street_positions(time)
        dx = np.abs(xy[:, None, 0] - xy[None, :, 0])
        dy = np.abs(xy[:, None, 1] - xy[None, :, 1])
        reach_x = (th.size[:, None, 0] + th.size[None, :, 0]) / 2
        reach_y = (th.size[:, None, 1] + th.size[None, :, 1]) / 2
        overlap = (dx < reach_x) & (dy < reach_y) & pairs
        assert not overlap.any(), np.argwhere(overlap)[:3]


def test_package_docstring_documents_every_knob_and_default() -> None:
    import re

    import models.synth as synth

    doc = synth.__doc__ or ""
    for name, field in SynthConfig.model_fields.items():
        found = re.search(rf"``{name}``\s*\[([^\]\s;/]+)", doc)
        assert found, f"knob {name} is not documented"
        shown, default = found.group(1), field.default
        if isinstance(default, bool):
            assert shown == str(default), name
        else:
            assert float(shown) == pytest.approx(float(default)), name


def test_objects_get_denser_as_the_ego_approaches() -> None:
    cfg = SynthConfig(beams=32, columns=512, dropout=0.0)
    renderer, frames = _frames(cfg, seed=6, frames=25)
    first, last = renderer.render(frames[0]), renderer.render(frames[-1])
    closer = 0
    denser = 0
    for box in first.boxes:
        later = [b for b in last.boxes if b.track_id == box.track_id]
        if not later or box.center[0] < 15:  # only things well ahead of the ego
            continue
        d0, d1 = np.hypot(*box.center[:2]), np.hypot(*later[0].center[:2])
        if d1 < d0 - 5:
            closer += 1
            n0 = int((split_label(first.labels)[1] == box.track_id).sum())
            n1 = int((split_label(last.labels)[1] == box.track_id).sum())
            denser += n1 > n0
    assert closer >= 3
    assert denser >= 0.75 * closer


def test_intensity_follows_material() -> None:
    cfg = SynthConfig(beams=32, columns=1024, intensity_noise=0.0)
    renderer, _ = _frames(cfg, seed=2, frames=1)
    fr = renderer.render(0)
    sem, _ = split_label(fr.labels)
    mean = {c: float(fr.points[sem == c, 3].mean()) for c in (cl.ROAD, cl.LANE_MARKING, cl.CAR)}
    assert mean[cl.LANE_MARKING] > 2 * mean[cl.ROAD]
    refl = cl.ground_reflectivity(cfg)
    assert refl[cl.G_ROAD] < refl[cl.G_PARKING] < refl[cl.G_SIDEWALK]
    flat = cl.ground_reflectivity(cfg.model_copy(update={"ground_contrast": 0.0}))
    assert flat[cl.G_ROAD] == flat[cl.G_PARKING] == flat[cl.G_SIDEWALK]


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (1.2, -0.8)])
def test_written_points_lie_on_the_scene_through_poses(
    tmp_path: Path, tilt: tuple[float, float]
) -> None:
    """End to end through the files: building points of every scan, moved by poses.txt and
    calib.txt's Tr into frame 0, lie on the faces of the scene's building boxes (a tilted
    mount: once frame 0's tilt is undone)."""
    cfg = SynthConfig(
        beams=32, columns=512, range_noise=0.0, sensor_pitch_deg=tilt[0], sensor_roll_deg=tilt[1]
    )
    generate_dataset(tmp_path, 1, 4, seed=8, config=cfg)
    seq = Sequence(tmp_path / "sequences" / "00")
    scene = build_scene(cfg, rng_stream(8, 0, 0), 4)
    ex, ey, eyaw = scene.ego[0]
    st = scene.static.take(scene.static.label == cl.BUILDING)
    n = len(st)
    boxes = st.moved(np.full((n, 2), [-ex, -ey]), np.zeros(n)).moved(
        np.zeros((n, 2)), np.full(n, -eyaw), dz=-cfg.sensor_height
    )
    assert seq.poses is not None
    checked = 0
    for i in range(len(seq)):
        sem, _ = split_label(read_label(seq.label_path(i)))
        pts = np.asarray(seq.scan(i)[sem == cl.BUILDING, :3], dtype=np.float64)
        p0 = pts @ seq.poses[i][:3, :3].T + seq.poses[i][:3, 3]
        p0 = p0 @ mount_rotation(*tilt).T  # frame 0's sensor frame -> gravity-aligned
        rel = p0[:, None, :] - boxes.center[None]
        c, s = np.cos(boxes.yaw)[None], np.sin(boxes.yaw)[None]
        local = np.stack(
            [c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1], rel[..., 2]], -1
        )
        q = np.abs(local) - boxes.half[None]
        dist = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
        assert np.abs(dist).min(axis=1).max() < 2e-3
        checked += len(pts)
    assert checked > 1000


@pytest.mark.parametrize("curvature", [0.0, 0.004, -0.0025])
def test_street_frame_round_trip_and_heading(curvature: float) -> None:
    street = StreetFrame(curvature)
    rng = np.random.default_rng(0)
    s, n = rng.uniform(-150, 250, 500), rng.uniform(-60, 60, 500)
    x, y = street.to_world(s, n)
    s2, n2 = street.to_street(x, y)
    np.testing.assert_allclose(s2, s, atol=1e-9)
    np.testing.assert_allclose(n2, n, atol=1e-9)
    # Moving along s at n = 0 goes in the heading direction, 1 m per metre of s.
    x0, y0 = street.to_world(s, np.zeros_like(s))
    x1, y1 = street.to_world(s + 1e-4, np.zeros_like(s))
    th = street.heading(s)
    np.testing.assert_allclose((x1 - x0) / 1e-4, np.cos(th), atol=1e-5)
    np.testing.assert_allclose((y1 - y0) / 1e-4, np.sin(th), atol=1e-5)


def test_ego_follows_a_bent_street() -> None:
    cfg = SynthConfig(beams=16, columns=256, max_curvature=0.005)
    bends = []
    for seed in range(4):
        scene = build_scene(cfg, rng_stream(seed, 0, 0), 40)
        travelled = np.linalg.norm(np.diff(scene.ego[:, :2], axis=0), axis=1).sum()
        turn = scene.ego[-1, 2] - scene.ego[0, 2]
        # Heading change = curvature x distance, up to the in-lane sway.
        assert abs(turn - scene.street.curvature * travelled) < 0.05
        bends.append(abs(turn))
    assert max(bends) > 0.05


def test_box_occlusion_codes_hand_made() -> None:
    """A car hidden behind a truck is 'largely occluded' (2); the truck is visible (0)."""
    from models.synth.scene import Scene, Things

    cfg = SynthConfig(beams=32, columns=1024, dropout=0.0, far_dropout=0.0)
    ground = GroundMap(
        region=np.full((400, 400), cl.G_ROAD, dtype=np.uint8),
        x0=-100.0,
        y0=-100.0,
        cell=0.5,
        heights=cl.ground_heights(cfg),
    )
    things = Things(
        label=np.array([cl.TRUCK, cl.CAR], dtype=np.uint32),
        base=np.array([cl.TRUCK, cl.CAR], dtype=np.uint32),
        instance=np.array([1, 2], dtype=np.uint32),
        size=np.array([[8.0, 2.5, 3.5], [4.0, 1.8, 1.5]]),
        start=np.array([[10.0, 0.0, 0.0], [25.0, 0.0, 0.0]]),
        yaw=np.zeros(2),
        speed=np.zeros(2),
    )
    parts = _prims(
        [
            (BOX, (0.0, 0.0, 1.75), (4.0, 1.25, 1.75), 0.0),
            (BOX, (0.0, 0.0, 0.75), (2.0, 0.9, 0.75), 0.0),
        ]
    )
    parts = Primitives(
        parts.kind, parts.center, parts.half, parts.yaw,
        things.label.copy(), things.instance.copy(), parts.reflect,
    )  # fmt: skip
    scene = Scene(
        ground=ground,
        static=Primitives.empty(),
        things=things,
        parts=parts,
        owner=np.array([0, 1], dtype=np.int64),
        ego=np.zeros((1, 3)),
        street=StreetFrame(0.0),
        config=cfg,
        materials={},
    )
    boxes = {b.track_id: b for b in Renderer(scene, cfg, 0, 0).render(0).boxes}
    assert boxes[1].occluded == 0
    assert 2 not in boxes or boxes[2].occluded == 2
    cfg_all = cfg.model_copy(update={"box_min_points": 0})
    boxes = {b.track_id: b for b in Renderer(scene, cfg_all, 0, 0).render(0).boxes}
    assert boxes[2].occluded == 2
