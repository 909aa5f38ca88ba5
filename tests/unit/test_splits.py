"""Labeled split helper: first X% of each sequence, explicit frames, absent-class warning."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from models.classmap import ClassMap
from models.errors import DataError, LayoutError
from models.sequence import find_sequences
from models.splits import AbsentClassWarning, labeled_count, make_split, parse_frame_list
from tests.unit.engine_data import make_dataset

CM = ClassMap.builtin()


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("split"), sequences=2, frames=10, points=200)


def test_labeled_count() -> None:
    assert labeled_count(10, 0.2) == 2
    assert labeled_count(11, 0.2) == 3  # ceil: never fewer labels than asked for
    assert labeled_count(3, 0.01) == 1
    assert labeled_count(5, 1.0) == 5
    with pytest.raises(ValueError, match="fraction"):
        labeled_count(5, 0.0)


def test_first_fraction_of_every_sequence(data: Path) -> None:
    with pytest.warns(AbsentClassWarning):
        split = make_split(find_sequences(data), 0.3, classmap=CM)
    by_seq: dict[str, list[int]] = {}
    for r in split.labeled:
        by_seq.setdefault(r.sequence.name, []).append(r.index)
    assert by_seq == {"00": [0, 1, 2], "01": [0, 1, 2]}
    assert len(split.unlabeled) == 14
    assert {(r.sequence.name, r.index) for r in split.unlabeled}.isdisjoint(
        {(r.sequence.name, r.index) for r in split.labeled}
    )
    js = split.to_json()
    assert sorted(len(v) for v in js["labeled"].values()) == [3, 3]


def test_explicit_frames(data: Path) -> None:
    frames = parse_frame_list("00:0-2,7;01:5")
    assert frames == {"00": [0, 1, 2, 7], "01": [5]}
    split = make_split(find_sequences(data), frames=frames)
    assert [(r.sequence.name, r.index) for r in split.labeled] == [
        ("00", 0),
        ("00", 1),
        ("00", 2),
        ("00", 7),
        ("01", 5),
    ]
    with pytest.raises(LayoutError, match="07"):
        make_split(find_sequences(data), frames={"07": [1]})
    with pytest.raises(DataError, match="outside"):
        make_split(find_sequences(data), frames={"00": [99]})
    for bad in ("00", "00:a", "00:3-1", ":1"):
        with pytest.raises(ValueError, match="frame list"):
            parse_frame_list(bad)


def test_absent_classes_are_named(data: Path) -> None:
    with pytest.warns(AbsentClassWarning, match="person") as rec:
        split = make_split(find_sequences(data), 0.2, classmap=CM)
    assert "road" not in split.absent_classes and "car" not in split.absent_classes
    assert "person" in split.absent_classes and "never be pseudo-labeled" in str(rec[0].message)


def test_labeled_frame_without_labels_is_an_error(data: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "d"
    shutil.copytree(data, copy)
    (copy / "sequences" / "00" / "labels" / "000001.label").unlink()
    with pytest.raises(DataError, match=r"000001\.label"):
        make_split(find_sequences(copy), 0.2)
    assert np.isfinite(labeled_count(4, 0.5))
