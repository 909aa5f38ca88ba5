"""Prometheus metrics: requests by route template and status, durations, upload bytes,
and the worker's per-task metrics (:mod:`app.task_metrics`, read from the job rows).

Each app gets its own registry so several apps in one process (tests) do not collide.
"""

from __future__ import annotations

import time
from typing import Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    generate_latest,
)
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.task_metrics import TaskMetrics


class Metrics:
    """The service's metric families in one registry."""

    def __init__(self, database_url: str | None = None) -> None:
        self.registry = CollectorRegistry()
        if database_url is not None:
            self.registry.register(TaskMetrics(database_url))
        self.requests = Counter(
            "concord_http_requests_total",
            "HTTP requests by route template, method and status.",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.duration = Histogram(
            "concord_http_request_duration_seconds",
            "HTTP request duration by route template and method (s).",
            ["route", "method"],
            registry=self.registry,
        )
        self.upload_bytes = Counter(
            "concord_upload_bytes_total",
            "Bytes received in sequence and frame uploads.",
            ["kind"],
            registry=self.registry,
        )
        self.uploads = Counter(
            "concord_uploads_total",
            "Uploads by kind and outcome (stored, duplicate, rejected).",
            ["kind", "outcome"],
            registry=self.registry,
        )

    def render(self) -> tuple[bytes, str]:
        """Exposition text and its content type."""
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


class MetricsMiddleware:
    """Pure ASGI middleware (no response buffering, so streamed downloads stay streamed)."""

    def __init__(self, app: ASGIApp, metrics: Metrics, api_prefix: str = "") -> None:
        self.app = app
        self.metrics = metrics
        self.api_prefix = api_prefix

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500}

        async def _send(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, _send)
        finally:
            route: Any = scope.get("route")
            # The template (/sequences/{sequence_id}), never the raw path: bounded label set.
            name = getattr(route, "path", None) or "unmatched"
            # Some FastAPI versions report the template without the include prefix.
            path = str(scope.get("path", ""))
            prefix = self.api_prefix + "/"
            if self.api_prefix and path.startswith(prefix) and not name.startswith(prefix):
                name = self.api_prefix + name
            method = scope.get("method", "")
            self.metrics.requests.labels(name, method, str(status["code"])).inc()
            self.metrics.duration.labels(name, method).observe(time.perf_counter() - start)
