"""Bootstrap intervals over drives and seeds, and the class-covering drive split."""

from __future__ import annotations

import numpy as np
import pytest

from bench.drive_split import DriveSplitError, labeled_drives, missing_classes
from bench.intervals import bootstrap, gap_closure, pooled_miou


def _conf(rng: np.random.Generator, s: int, d: int, acc: float) -> np.ndarray:
    """(s, d, 3, 3) confusions of a 3-class problem (class 0 ignored), ``acc`` right."""
    out = np.zeros((s, d, 3, 3), np.int64)
    for i in range(s):
        for j in range(d):
            gt = rng.integers(1, 3, 400)
            pred = np.where(rng.random(400) < acc, gt, 3 - gt)
            np.add.at(out[i, j], (pred, gt), 1)
    return out


def test_identical_drives_give_a_zero_width_interval() -> None:
    one = np.zeros((1, 1, 3, 3), np.int64)
    one[0, 0, 1, 1], one[0, 0, 2, 2], one[0, 0, 1, 2] = 30, 10, 10
    conf = np.tile(one, (2, 5, 1, 1))
    res = bootstrap({"a": conf}, ignore=(0,), draws=50)
    # IoU class 1 = 30 / 40, class 2 = 10 / 20 -> mIoU 0.625
    assert res["miou"]["a"] == [0.625, 0.625, 0.625]
    assert pooled_miou(conf, (0,)) == pytest.approx(0.625)


def test_interval_covers_the_point_and_differences_are_paired() -> None:
    rng = np.random.default_rng(0)
    a = _conf(rng, 2, 12, 0.8)
    res = bootstrap({"a": a, "same": a.copy()}, ignore=(0,), differences=[("a", "same")])
    mean, lo, hi = res["miou"]["a"]
    assert lo < mean < hi and hi - lo < 0.1
    assert res["difference"]["a - same"] == [0.0, 0.0, 0.0]  # paired draws: no noise


def test_gap_closure_from_pooled_means() -> None:
    rng = np.random.default_rng(1)
    s20, st, orc = _conf(rng, 2, 12, 0.6), _conf(rng, 2, 12, 0.7), _conf(rng, 2, 12, 0.8)
    res = bootstrap(
        {"s20": s20, "st": st, "oracle": orc}, ignore=(0,), gap=("st", "s20", "oracle"), draws=200
    )
    means = {m: pooled_miou(c, (0,)) for m, c in (("s20", s20), ("st", st), ("oracle", orc))}
    want = gap_closure(means["st"], means["s20"], means["oracle"])
    assert res["gap_closure"][0] == pytest.approx(want, abs=1e-4)
    assert res["gap_closure"][1] < want < res["gap_closure"][2]
    assert np.isnan(gap_closure(0.5, 0.4, 0.4))


def test_bootstrap_needs_matching_shapes() -> None:
    with pytest.raises(ValueError, match="same"):
        bootstrap(
            {"a": np.zeros((2, 3, 3, 3), np.int64), "b": np.zeros((2, 4, 3, 3), np.int64)}, (0,)
        )


def test_split_covers_every_class_the_drives_hold() -> None:
    counts = np.zeros((10, 4), np.int64)
    counts[:, 1] = 100  # everywhere
    counts[7, 2] = 5  # one drive only: it must be labeled
    # class 3 never appears: not required
    pick, attempt = labeled_drives(counts, 0.2, seed=3, classes=[1, 2, 3])
    assert len(pick) == 2 and 7 in pick
    assert missing_classes(counts, pick, [1, 2, 3]) == []
    assert labeled_drives(counts, 0.2, seed=3, classes=[1, 2, 3]) == (pick, attempt)


def test_split_that_cannot_cover_names_the_classes() -> None:
    counts = np.zeros((10, 4), np.int64)
    counts[0, 1] = counts[1, 2] = counts[2, 3] = 1  # three one-drive classes, one labeled drive
    with pytest.raises(DriveSplitError, match="missing"):
        labeled_drives(counts, 0.1, seed=0, classes=[1, 2, 3], attempts=50)
