"""The encoder's neighbour radius follows the time between scans (times.txt), not the
frame count, so a dataset at another scan rate or with dropped scans keeps it matched."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from models.dataset import prepare_window
from models.errors import TimesCountError
from models.formats.semantickitti import write_times
from models.networks.config import EncoderConfig, NetworkConfig
from models.sequence import Sequence
from tests.unit.engine_data import make_sequence


def _at_rate(root: Path, times: np.ndarray) -> Sequence:
    make_sequence(root, frames=len(times), points=800)
    write_times(root / "times.txt", times)
    return Sequence(root)


def test_radius_counts_scan_periods_when_the_frame_has_a_time() -> None:
    enc = EncoderConfig()  # 0.9 m * (1 + 0.5 gap), gap in 0.1 s scans
    assert enc.radius(2) == pytest.approx(1.8)  # no time: frames
    assert enc.radius(2, seconds=0.2) == pytest.approx(1.8)  # 10 Hz: the same
    assert enc.radius(1, seconds=-0.4) == pytest.approx(2.7)  # 2.5 Hz: 4 scans' motion
    assert enc.radius(-1, seconds=-0.2) == pytest.approx(1.8)  # a dropped scan: 2 periods
    per_frame = EncoderConfig(scan_period=None)
    assert per_frame.radius(1, seconds=0.4) == pytest.approx(1.35)


def test_window_carries_each_frame_time_relative_to_the_reference(tmp_path: Path) -> None:
    seq = _at_rate(tmp_path / "s", np.arange(5) * 0.4)
    w = seq.window(2, 1, 2)
    assert w.seconds is not None
    assert sorted(w.seconds) == [-1, 0, 1, 2]
    assert w.seconds[-1] == pytest.approx(-0.4) and w.seconds[2] == pytest.approx(0.8)
    assert seq.window(2).seconds is None  # one scan needs no times
    (tmp_path / "s" / "times.txt").unlink()
    assert Sequence(tmp_path / "s").window(2, 1, 1).seconds is None


def test_a_slower_sensor_widens_the_search_like_a_larger_growth(tmp_path: Path) -> None:
    """At 2.5 Hz the default encoder finds exactly the neighbours a per-frame encoder with
    four times the growth finds; at 10 Hz exactly those of the per-frame default."""
    slow = _at_rate(tmp_path / "slow", np.arange(5) * 0.4).window(2, 2, 2)
    fast = _at_rate(tmp_path / "fast", np.arange(5) * 0.1).window(2, 2, 2)
    timed = NetworkConfig(past=2, future=2)
    frames = NetworkConfig(past=2, future=2, encoder=EncoderConfig(scan_period=None))
    grown = NetworkConfig(
        past=2, future=2, encoder=EncoderConfig(scan_period=None, radius_growth=2.0)
    )
    assert np.array_equal(prepare_window(slow, timed).nbr_idx, prepare_window(slow, grown).nbr_idx)
    assert not np.array_equal(
        prepare_window(slow, timed).nbr_idx, prepare_window(slow, frames).nbr_idx
    )
    assert np.array_equal(prepare_window(fast, timed).nbr_idx, prepare_window(fast, frames).nbr_idx)


def test_times_of_another_length_are_refused_naming_the_file(tmp_path: Path) -> None:
    seq = _at_rate(tmp_path / "s", np.arange(4) * 0.1)
    write_times(tmp_path / "s" / "times.txt", np.arange(3) * 0.1)
    with pytest.raises(TimesCountError, match="3 times for 4 scans") as err:
        Sequence(seq.root).window(1, 1, 1)
    assert "times.txt" in str(err.value)


def test_networks_saved_before_times_keep_counting_frames(tmp_path: Path) -> None:
    net = NetworkConfig(past=1, future=1)
    path = tmp_path / "old.pt"
    save_checkpoint(path, Checkpoint(net, "x: 1\n", {}, train_config={"network": {}}))
    doc = torch.load(path, weights_only=True)
    old = net.model_dump(mode="json")
    del old["encoder"]["scan_period"]  # as written before the field existed
    doc["network"], doc["train_config"] = json.dumps(old), json.dumps({"network": old})
    torch.save(doc, path)
    loaded = load_checkpoint(path)
    assert loaded.network.encoder.scan_period is None
    assert loaded.train_config["network"]["encoder"]["scan_period"] is None
    resaved = tmp_path / "resaved.pt"  # and stays so once saved again
    save_checkpoint(resaved, loaded)
    assert load_checkpoint(resaved).network.encoder.scan_period is None
    assert NetworkConfig().encoder.scan_period == 0.1  # new networks count time
