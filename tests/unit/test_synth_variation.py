"""Diverse worlds: every drive draws its config from the documented ranges, the same
seed gives the same bytes, drives differ, and the shape variants stay inside their boxes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from models.formats.boxes import points_in_box, read_boxes
from models.formats.semantickitti import read_bin, read_label, split_label
from models.synth import SynthConfig, generate_dataset
from models.synth import classes as cl
from models.synth import variation as va
from models.synth.generate import Renderer, rng_stream
from models.synth.scene import build_scene

DIVERSE = SynthConfig(beams=16, columns=256, diverse=True)


def _drives(n: int) -> list[SynthConfig]:
    return [va.draw_drive(DIVERSE, rng_stream(3, k, 0)) for k in range(n)]


def test_drawn_drives_stay_in_their_documented_ranges() -> None:
    drives = _drives(60)
    for name, (lo, hi) in va.UNIFORM.items():
        vals = np.array([getattr(d, name) for d in drives])
        assert vals.min() >= lo and vals.max() <= hi, name
        assert vals.max() - vals.min() > 0.3 * (hi - lo), name  # actually spread
    for name in va.DENSITIES:
        ratio = np.array([getattr(d, name) for d in drives]) / getattr(DIVERSE, name)
        assert ratio.min() >= 0.5 - 1e-9 and ratio.max() <= 2.0 + 1e-9, name
    lanes = {d.lanes_per_direction for d in drives}
    assert lanes == {1, 2}
    bikes = np.array([d.bike_lane_width for d in drives])
    assert (bikes == 0).any() and ((bikes >= 1.2) & (bikes <= 2.0)).any()
    assert all(d.shape_variants and d.material_jitter == 0.25 and not d.diverse for d in drives)


def test_draw_is_deterministic_and_a_plain_config_is_kept() -> None:
    a = va.draw_drive(DIVERSE, rng_stream(5, 2, 0))
    b = va.draw_drive(DIVERSE, rng_stream(5, 2, 0))
    assert a == b
    assert a != va.draw_drive(DIVERSE, rng_stream(5, 3, 0))
    plain = SynthConfig()
    assert va.draw_drive(plain, rng_stream(5, 2, 0)) is plain


def test_material_factors_within_jitter() -> None:
    cfg = SynthConfig(material_jitter=0.25)
    f = cl.material_factors(cfg, np.random.default_rng(0))
    vals = np.array(list(f.values()))
    assert set(f) == set(cl.MATERIAL_IDS)
    assert vals.min() >= 0.75 and vals.max() <= 1.25 and vals.std() > 0.05
    assert set(cl.material_factors(SynthConfig(), np.random.default_rng(0)).values()) == {1.0}
    table = cl.object_reflectivity(cfg, f)
    assert table[cl.CAR] == pytest.approx(cl.OBJECT_REFLECTIVITY[cl.CAR] * f[cl.CAR])
    assert table[cl.MOVING_ID[cl.CAR]] == table[cl.CAR]


def test_diverse_dataset_is_byte_identical_and_its_drives_differ(tmp_path: Path) -> None:
    for name in ("a", "b"):
        generate_dataset(tmp_path / name, sequences=3, frames=2, seed=11, config=DIVERSE)
    files = sorted(
        p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file()
    )
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    drives = [
        json.loads((tmp_path / "a" / "sequences" / f"{k:02d}" / "synth-drive.json").read_text())
        for k in range(3)
    ]
    widths = {d["config"]["lane_width"] for d in drives}
    heights = {d["config"]["sensor_height"] for d in drives}
    assert len(widths) == 3 and len(heights) == 3


def test_shape_variants_put_every_thing_point_inside_its_box(tmp_path: Path) -> None:
    cfg = SynthConfig(
        beams=32,
        columns=1024,
        range_noise=0.0,
        shape_variants=True,
        van_fraction=0.5,
        bus_fraction=0.5,
        child_fraction=0.5,
        pedestrian_density=20.0,
        cyclist_density=6.0,
    )
    generate_dataset(tmp_path, 1, 2, seed=4, config=cfg)
    seq = tmp_path / "sequences" / "00"
    seen: set[int] = set()
    for i in range(2):
        pts = read_bin(seq / "velodyne" / f"{i:06d}.bin")
        sem, inst = split_label(read_label(seq / "labels" / f"{i:06d}.label"))
        seen |= set(np.unique(sem).tolist())
        for box in read_boxes(seq / "boxes" / f"{i:06d}.txt"):
            mine = inst == box.track_id
            if mine.sum() < 5:
                continue
            inside = points_in_box(pts[mine, :3].astype(np.float64), box, margin=-1e-3)
            assert inside.all(), (box.type, inside.mean())
    assert {cl.BUS, cl.PERSON, cl.BICYCLIST, cl.CAR} <= seen


def test_vans_buses_and_children_appear_in_their_shares() -> None:
    cfg = SynthConfig(van_fraction=0.3, bus_fraction=0.2, child_fraction=0.25, shape_variants=True)
    scene = build_scene(cfg, rng_stream(2, 0, 0), 60)
    th = scene.things
    cars = th.base == cl.CAR
    tall_cars = (th.size[cars, 2] > 1.88).mean()  # vans are 1.9-2.4 m, cars below 1.85
    assert 0.1 < tall_cars < 0.6
    assert (th.base == cl.BUS).sum() >= 1
    people = th.size[th.base == cl.PERSON, 2]
    assert ((people < 1.45).mean()) == pytest.approx(0.25, abs=0.15)
    # the renderer uses the drive's own config in a diverse world
    d = build_scene(DIVERSE, rng_stream(2, 0, 0), 3)
    r = Renderer(d, DIVERSE, 2, 0)
    assert r.cfg == d.config and r.cfg.sensor_height != DIVERSE.sensor_height
