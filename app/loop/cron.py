"""Five-field cron expressions (``minute hour day-of-month month day-of-week``, UTC;
``*``, ``*/s``, ``a-b``, ``a-b/s`` and lists), for the retraining policy's cron trigger.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

_FIELDS = (
    ("minute", 0, 59),
    ("hour", 0, 23),
    ("day of month", 1, 31),
    ("month", 1, 12),
    ("day of week", 0, 7),
)  # 7 = Sunday too


@dataclass(frozen=True)
class Cron:
    """A parsed cron expression: the allowed values of each field."""

    minutes: frozenset[int]
    hours: frozenset[int]
    days: frozenset[int]
    months: frozenset[int]
    weekdays: frozenset[int]  # 0 = Sunday
    days_any: bool
    weekdays_any: bool

    def matches(self, t: datetime) -> bool:
        """Does minute ``t`` (UTC) match? Day-of-month and day-of-week OR when both are set."""
        if t.minute not in self.minutes or t.hour not in self.hours or t.month not in self.months:
            return False
        dom = t.day in self.days
        dow = (t.isoweekday() % 7) in self.weekdays
        if self.days_any or self.weekdays_any:
            return dom and dow
        return dom or dow


def _parse_field(text: str, name: str, lo: int, hi: int) -> frozenset[int]:
    out: set[int] = set()
    for part in text.split(","):
        rng, _, step_s = part.partition("/")
        try:
            step = int(step_s) if step_s else 1
            if rng == "*":
                a, b = lo, hi
            elif "-" in rng:
                a_s, b_s = rng.split("-", 1)
                a, b = int(a_s), int(b_s)
            else:
                a = int(rng)
                b = hi if step_s else a
        except ValueError:
            raise ValueError(f"cron {name}: {part!r} is not a number, range or '*'") from None
        if step < 1 or not (lo <= a <= hi and lo <= b <= hi) or a > b:
            raise ValueError(f"cron {name}: {part!r} outside {lo}-{hi}")
        out.update(range(a, b + 1, step))
    if name == "day of week" and 7 in out:
        out = (out - {7}) | {0}
    return frozenset(out)


def parse_cron(expr: str) -> Cron:
    """Parse ``"m h dom mon dow"``; raises ``ValueError`` naming the bad field."""
    parts = expr.split()
    if len(parts) != 5:
        raise ValueError(f"cron expression {expr!r} needs 5 fields (minute hour dom month dow)")
    sets = [_parse_field(p, n, lo, hi) for p, (n, lo, hi) in zip(parts, _FIELDS, strict=True)]
    minutes, hours, days, months, weekdays = sets
    return Cron(
        minutes,
        hours,
        days,
        months,
        weekdays,
        days_any=parts[2] == "*",
        weekdays_any=parts[4] == "*",
    )


def cron_due(expr: str, last_run: datetime, now: datetime, horizon_days: int = 400) -> bool:
    """True when some minute in ``(last_run, now]`` matches ``expr`` (UTC)."""
    cron = parse_cron(expr)
    start = _utc(last_run).replace(second=0, microsecond=0) + timedelta(minutes=1)
    end = _utc(now)
    if start > end:
        return False
    start = max(start, end - timedelta(days=horizon_days))
    day = start.replace(hour=0, minute=0)
    # Walk days, then only the allowed hours and minutes: at most ~400 * 24 * 60 checks.
    while day <= end:
        if day.month in cron.months:
            for h in sorted(cron.hours):
                for m in sorted(cron.minutes):
                    t = day.replace(hour=h, minute=m)
                    if start <= t <= end and cron.matches(t):
                        return True
        day += timedelta(days=1)
    return False


def _utc(t: datetime) -> datetime:
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)
