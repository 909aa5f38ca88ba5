"""Beat's retraining tick: the policy itself is :mod:`app.loop.retrain`."""

from __future__ import annotations

from typing import Any

from app.loop.enqueue import RETRAIN_TICK_TASK
from app.loop.retrain import retrain_tick
from worker.celery_app import celery_app, sender


@celery_app.task(name=RETRAIN_TICK_TASK, ignore_result=True)
def retrain_tick_task(**_: Any) -> list[int]:
    """The beat entry point."""
    return retrain_tick(sender=sender())
