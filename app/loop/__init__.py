"""The annotation loop: the service's domain layer, between the HTTP and Celery edges and
``models/``. Plain typed functions over a database session and the blob store:

* :mod:`~app.loop.jobs` -- job rows, claims, heartbeats, progress, finish, retry;
* :mod:`~app.loop.enqueue` -- sending a job id to its queue by task name;
* :mod:`~app.loop.materialize` -- a project as a SemanticKITTI folder for ``models/``;
* :mod:`~app.loop.training` -- training and registering a model (CLI and worker);
* :mod:`~app.loop.pseudo_label` -- pseudo-labeling a project, step by step;
* :mod:`~app.loop.review` -- review priority and decisions;
* :mod:`~app.loop.retrain` -- the retraining policy and the promotion rule;
* :mod:`~app.loop.export` -- the one SemanticKITTI zip exporter;
* :mod:`~app.loop.job_bodies` -- what each job type does, over the steps above.

Routes translate HTTP to these calls; Celery tasks (``worker/``) translate messages to them.
``docs/life-of-a-scan.md`` follows one scan through them.
"""
