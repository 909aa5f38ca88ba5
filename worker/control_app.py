"""The Celery app of the control worker (``concord worker --queues control``, compose's
``worker-control``): the same app, importing only the modules of beat's tasks (reconcile,
retrain tick), so the process never loads torch and the networks. Only those tasks are
routed to the control queue (``celery_config``)."""

from __future__ import annotations

from worker.celery_app import CONTROL_TASK_MODULES, celery_app

celery_app.conf.imports = CONTROL_TASK_MODULES

__all__ = ["celery_app"]
