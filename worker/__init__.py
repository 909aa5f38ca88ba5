"""Celery app and tasks: thin wrappers that load inputs, call ``models``, store results."""
