"""bench.temporal_gain: one tiny world, both models measured on the same frames."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.temporal_gain import markdown, measure
from models.splits import AbsentClassWarning


def test_measure_reports_both_models_and_their_difference(tmp_path: Path) -> None:
    # 4 beams x 32 columns x 5 frames: the labeled frames lack several classes, and say so
    with pytest.warns(AbsentClassWarning, match="classes absent from the labeled set"):
        row = measure(
            {"dropout": 0.3},
            2,
            tmp_path,
            ("teacher_3", "oracle"),
            frames=5,
            beams=4,
            columns=32,
            eval_frames=3,
            val_frames=2,
            test_sequences=1,
            train_sequences=5,
            val_sequences=1,
            split="first_frames",  # too tiny a world for a class-covering drive split
        )
    assert row["synth"] == {"dropout": 0.3} and row["steps"] == 2 and row["beams"] == 4
    assert row["points_per_scan"] > 0
    for part in ("unlabeled", "test"):
        t, s = row["teacher_1"][part], row["supervised_20"][part]
        assert 0.0 <= t <= 1.0 and 0.0 <= s <= 1.0
        assert row[f"gain_{part}"] == round(t - s, 4)
    for extra in ("teacher_3", "oracle"):
        assert 0.0 <= row[extra]["test"] <= 1.0
    table = markdown({"tiny": row})
    # the world, then every Scale field the run changed (test_sequences is recorded always)
    note = (
        "`frames=5` `beams=4` `columns=32` `eval_frames=3` `val_frames=2` "
        "`train_sequences=5` `val_sequences=1` `split=first_frames`"
    )
    assert f'| tiny `{{"dropout": 0.3}}` {note} | 2 |' in table
    assert table.splitlines()[-1].endswith(f"| {row['oracle']['test']} |")
