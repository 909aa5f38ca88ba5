"""``python -m bench.run --experiment NAME --set FIELD=VALUE``: Scale overrides."""

from __future__ import annotations

import dataclasses

import pytest

from bench.run import overrides
from bench.segmentation import FULL, base_config, network, single_scan_config
from models.training import with_window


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


def test_single_scan_backbone_override_leaves_the_teachers_alone() -> None:
    scale = dataclasses.replace(
        FULL, **overrides(["single_scan_backbone={'channels': (48, 64, 96), 'head_channels': 64}"])
    )
    base = base_config(scale, 20)
    single = single_scan_config(base, scale)
    assert single.network.backbone.channels == (48, 64, 96)
    assert single.network.backbone.head_channels == 64
    assert single.network.backbone.cell_size == base.network.backbone.cell_size  # the rest kept
    assert with_window(base, 3, 3).network.backbone == base_config(FULL, 20).network.backbone
    assert single_scan_config(base, FULL) == base  # no overrides: the same config
    with pytest.raises(ValueError, match="chanels"):  # a typo is an error, not a no-op
        single_scan_config(base, dataclasses.replace(FULL, single_scan_backbone={"chanels": 8}))


def test_class_weighting_override_reaches_teachers_and_single_scan_models() -> None:
    scale = dataclasses.replace(FULL, **overrides(["class_weighting='inverse_sqrt'"]))
    base = base_config(scale, 20)
    assert with_window(base, 3, 3).class_weighting == "inverse_sqrt"
    assert single_scan_config(base, scale).class_weighting == "inverse_sqrt"
    assert base_config(FULL, 20).class_weighting == "none"
    with pytest.raises(ValueError, match="class_weighting"):  # pydantic names a bad scheme
        base_config(dataclasses.replace(FULL, class_weighting="inverse"), 20)  # type: ignore[arg-type]


def test_student_targets_is_one_of_the_recipes() -> None:
    soft = dataclasses.replace(FULL, **overrides(['student_targets="soft"']))
    assert soft.student_targets == "soft" and FULL.student_targets == "theta"
    with pytest.raises(ValueError, match="student_targets 'hot': one of theta, all, soft"):
        dataclasses.replace(FULL, student_targets="hot")
    with pytest.raises(ValueError, match=r"^--set: student_targets 'hot': one of"):
        overrides(['student_targets="hot"'])
