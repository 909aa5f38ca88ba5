"""``python -m bench.run --experiment NAME --set FIELD=VALUE``: Scale overrides."""

from __future__ import annotations

import dataclasses

import pytest

from bench.run import overrides
from bench.segmentation import FULL, base_config, network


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


def test_encoder_override_reaches_every_model_config() -> None:
    scale = dataclasses.replace(FULL, **overrides(["encoder={'radius_growth': 2.0}"]))
    assert base_config(scale, 20).network.encoder.radius_growth == 2.0
    assert network(20, 3, 3, scale.encoder).encoder.radius(3) == pytest.approx(0.9 * 7.0)
    assert network(20, 3, 3).encoder == base_config(FULL, 20).network.encoder  # defaults
    with pytest.raises(ValueError, match="radius_grwth"):  # a typo is an error, not a no-op
        network(20, 1, 1, {"radius_grwth": 2.0})
