"""``python -m bench.run --experiment NAME --set FIELD=VALUE``: Scale overrides."""

from __future__ import annotations

import pytest

from bench.run import overrides


def test_overrides_read_python_literals_of_scale_fields() -> None:
    got = overrides(["teacher_views=8", "synth={'dropout': 0.2}", "single_scan_seeds=(0, 1)"])
    assert got == {"teacher_views": 8, "synth": {"dropout": 0.2}, "single_scan_seeds": (0, 1)}


@pytest.mark.parametrize(
    ("pair", "reason"),
    [("nope=1", "FIELD one of Scale's"), ("frames", "FIELD=VALUE"), ("frames=abc", "literal")],
)
def test_bad_overrides_name_the_pair(pair: str, reason: str) -> None:
    with pytest.raises(ValueError, match=reason) as err:
        overrides([pair])
    assert repr(pair) in str(err.value)
