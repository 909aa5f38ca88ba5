"""Retraining policy: count trigger, cron trigger, promotion rule."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from app.loop.cron import cron_due, parse_cron
from app.loop.retrain import count_due, decide_promotion


def utc(*a: int) -> datetime:
    return datetime(*a, tzinfo=UTC)


def test_count_trigger() -> None:
    assert count_due(5, 5)
    assert count_due(6, 5)
    assert not count_due(4, 5)
    assert not count_due(100, None)
    assert not count_due(100, 0)


def test_cron_parse_fields() -> None:
    c = parse_cron("*/15 2-4 * * 1,7")
    assert c.minutes == {0, 15, 30, 45}
    assert c.hours == {2, 3, 4}
    assert c.weekdays == {0, 1}
    for bad in ("* * *", "61 * * * *", "a * * * *", "*/0 * * * *", "5-1 * * * *"):
        with pytest.raises(ValueError, match="cron"):
            parse_cron(bad)


def test_cron_due_windows() -> None:
    # Daily at 03:00 UTC.
    assert cron_due("0 3 * * *", utc(2026, 1, 1, 2, 0), utc(2026, 1, 1, 3, 0))
    assert not cron_due("0 3 * * *", utc(2026, 1, 1, 3, 0), utc(2026, 1, 1, 4, 0))
    assert cron_due("0 3 * * *", utc(2026, 1, 1, 3, 0), utc(2026, 1, 2, 3, 5))
    assert not cron_due("0 3 * * *", utc(2026, 1, 1, 4, 0), utc(2026, 1, 1, 3, 0))
    # Mondays only (2026-01-05 is a Monday).
    assert cron_due("30 12 * * 1", utc(2026, 1, 4, 0, 0), utc(2026, 1, 5, 12, 30))
    assert not cron_due("30 12 * * 1", utc(2026, 1, 5, 12, 31), utc(2026, 1, 11, 23, 59))
    # Day of month OR day of week when both are restricted.
    assert cron_due("0 0 15 * 1", utc(2026, 1, 14, 1, 0), utc(2026, 1, 15, 0, 0))
    # Naive datetimes are taken as UTC.
    assert cron_due("* * * * *", datetime(2026, 1, 1, 0, 0), datetime(2026, 1, 1, 0, 1))


def test_promotion_rule_records_both_numbers() -> None:
    first = decide_promotion(0.4, None)
    assert first.promote and first.incumbent is None
    better = decide_promotion(0.5, 0.4)
    assert better.promote and better.as_dict()["incumbent_miou"] == 0.4
    worse = decide_promotion(0.39, 0.4)
    assert not worse.promote and "does not beat" in worse.reason
    tie = decide_promotion(0.4, 0.4)
    assert not tie.promote
    assert not decide_promotion(0.405, 0.4, min_gain=0.01).promote
