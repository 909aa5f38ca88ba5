"""Pure parts behind the review page: the binary frame payload, moving neighbour scans by
the poses, the next cron run, and the class legend's colours."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from app.class_legend import class_legend
from app.project_summary import next_cron_run
from app.viewer_payload import move_into, pack, stride_for, unpack
from models.classmap import ClassMap


def test_payload_round_trip_is_aligned_and_exact() -> None:
    rng = np.random.default_rng(0)
    arrays = {
        "xyz": rng.normal(size=(7, 3)).astype(np.float32),
        "label": rng.integers(0, 2**32, 7, dtype=np.uint32),
        "votes": rng.integers(1, 4, 5).astype(np.uint8),  # 5 bytes: padding follows
        "offset": np.array([-2, 1, 3], np.int8),
        "empty": np.zeros((0, 3), np.float32),
        "big_endian": np.arange(3, dtype=">f4"),
    }
    payload = pack({"point_count": 7, "note": "ü"}, arrays)
    header, back = unpack(payload)
    assert header["point_count"] == 7 and header["note"] == "ü"
    n = int.from_bytes(payload[4:8], "little")
    assert n % 8 == 0
    for name, a in arrays.items():
        assert header["arrays"][name]["offset"] % 8 == 0
        assert back[name].shape == a.shape and np.array_equal(back[name], a)
    assert back["big_endian"].dtype.byteorder in "<="  # sent little-endian
    with pytest.raises(ValueError, match="magic"):
        unpack(b"XXXX" + payload[4:])


def test_move_into_is_the_relative_pose() -> None:
    rng = np.random.default_rng(1)

    def pose(yaw: float, t: list[float]) -> np.ndarray:
        c, s = np.cos(yaw), np.sin(yaw)
        p = np.eye(4)
        p[:2, :2] = [[c, -s], [s, c]]
        p[:3, 3] = t
        return p

    a, b = pose(0.3, [10.0, -2.0, 0.5]), pose(-0.1, [12.0, 1.0, 0.4])
    xyz = rng.normal(scale=30, size=(100, 3)).astype(np.float32)
    want = (np.linalg.inv(b) @ a @ np.c_[xyz, np.ones(100)].T).T[:, :3]
    got = move_into(xyz, a, b)
    assert got.dtype == np.float32 and np.allclose(got, want, atol=1e-4)
    assert np.allclose(move_into(xyz, a, a), xyz, atol=1e-4)


def test_stride_keeps_the_budget() -> None:
    assert stride_for(100, 1000) == 1
    assert stride_for(1000, 1000) == 1
    assert stride_for(1001, 1000) == 2
    for total, budget in ((480_000, 200_000), (7, 2), (5, 0)):
        s = stride_for(total, budget)
        assert len(range(0, total, s)) <= max(1, budget)


def test_next_cron_run() -> None:
    t = dt.datetime(2026, 1, 1, 5, 0, tzinfo=dt.UTC)
    assert next_cron_run("0 3 * * *", t) == dt.datetime(2026, 1, 2, 3, 0, tzinfo=dt.UTC)
    at = dt.datetime(2026, 1, 1, 10, 7, 30, tzinfo=dt.UTC)
    assert next_cron_run("*/15 * * * *", at) == dt.datetime(2026, 1, 1, 10, 15, tzinfo=dt.UTC)
    on_the_minute = dt.datetime(2026, 1, 1, 10, 15, tzinfo=dt.UTC)  # strictly after
    assert next_cron_run("*/15 * * * *", on_the_minute).minute == 30  # type: ignore[union-attr]
    assert next_cron_run("0 0 29 2 *", t, horizon_days=30) is None
    with pytest.raises(ValueError, match="cron"):
        next_cron_run("61 * * * *", t)


def test_class_legend_is_rgb_in_training_order() -> None:
    cmap = ClassMap.builtin("semantic-kitti")
    legend = class_legend(cmap)
    assert [c["train_id"] for c in legend["classes"]] == list(range(cmap.num_classes))
    by_name = {c["name"]: c for c in legend["classes"]}
    assert by_name["car"]["color"] == [100, 150, 245]  # BGR [245, 150, 100] in the YAML
    assert by_name["vegetation"]["color"] == [0, 175, 0]
    assert by_name["unlabeled"]["ignored"] and not by_name["car"]["ignored"]
    raw = {r["raw_id"]: r for r in legend["raw"]}
    assert raw[252]["name"] == "moving-car" and raw[252]["train_id"] == by_name["car"]["train_id"]
