"""The FastAPI application factory."""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from app import problems
from app.body_limit import JsonBodyLimit
from app.metrics import Metrics, MetricsMiddleware
from app.routes import (
    admin,
    frames,
    health,
    jobs,
    models,
    projects,
    pseudo_labels,
    review,
    sequences,
    ui,
    viewer,
)
from app.schemas import drop_null
from app.settings import Settings, get_settings
from app.storage import BlobStore

API_PREFIX = "/api/v1"

DESCRIPTION = """Annotation assist for LiDAR sequences: upload SemanticKITTI sequences, let a
concordance of temporal teachers pseudo-label them, review, and download labels.

Every endpoint except health needs an API key in the `X-API-Key` header (configurable).
Every error is an RFC 9457 `application/problem+json` object."""


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app for ``settings`` (default: from ``CONCORD_*`` env).

    Health routes live at the root (``/healthz``, ``/readyz``, ``/metrics``); everything else
    under ``/api/v1``. No database connection is opened here: engines are created lazily per
    process (see :mod:`app.db.session`).
    """
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        yield
        from app.db.session import dispose_all

        dispose_all()

    app = FastAPI(
        title="Concord",
        version="0.1.0",
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    metrics = Metrics(settings.database_url)
    app.state.settings = settings
    app.state.store = BlobStore(settings.blob_dir)
    app.state.store.sweep_scratch()  # leftovers of uploads a crash interrupted
    app.state.metrics = metrics
    problems.install(app)
    # Probes and scrapers expect /healthz, /readyz and /metrics at the root.
    app.include_router(health.router)
    app.include_router(ui.router)  # the review page at /ui (and / redirects there)
    # Review first: routing tries every route of the routers before the matching one, and
    # with many reviewers the claims and the queue are the busiest requests (no path of
    # one router matches another's, so the order changes no answer).
    api = (review, projects, sequences, frames, pseudo_labels, models, admin, jobs, viewer)
    for module in api:
        app.include_router(module.router, prefix=API_PREFIX)
    app.add_middleware(JsonBodyLimit, limit=settings.max_json_bytes)
    app.add_middleware(MetricsMiddleware, metrics=metrics, api_prefix=API_PREFIX)
    app.openapi = lambda: _openapi_with_problems(app, settings.api_key_header)  # type: ignore[method-assign]
    logging.getLogger("concord").setLevel(settings.log_level)
    return app


def _openapi_with_problems(app: FastAPI, key_header: str = "X-API-Key") -> dict[str, Any]:
    """The OpenAPI document with every error response declared as problem+json, and the
    API key every operation under the API prefix needs (401 without it)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi

    doc = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes
    )
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    schemas["Problem"] = problems.ProblemDoc.model_json_schema()
    ref = {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
    doc["components"]["securitySchemes"] = {
        "ApiKey": {"type": "apiKey", "in": "header", "name": key_header}
    }
    for path, ops in doc.get("paths", {}).items():
        for op in ops.values():
            responses = op.setdefault("responses", {})
            if path.startswith(API_PREFIX + "/"):
                op["security"] = [{"ApiKey": []}]
                responses.setdefault("401", {"description": "Missing, invalid or revoked API key"})
            for code, resp in responses.items():
                if code[0] in "45":
                    resp["content"] = ref
            responses.setdefault("default", {"description": "Error (RFC 9457)", "content": ref})
    for name, schema in schemas.items():
        if name.startswith("Body_"):  # multipart forms: an absent field is the only null
            drop_null(schema, set(schema.get("properties", {})))
    schemas.pop("HTTPValidationError", None)
    schemas.pop("ValidationError", None)
    app.openapi_schema = doc
    return doc


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory app.main:app_from_env``."""
    app = create_app(get_settings())
    # What is imported and built by now lives as long as the process. Frozen, the garbage
    # collector stops walking it in every full collection: those pauses (tens of ms)
    # stalled every request in flight at once and set the p99 of claims.
    gc.collect()
    gc.freeze()
    return app
