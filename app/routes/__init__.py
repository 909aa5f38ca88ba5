"""HTTP routes under ``/api/v1``, one module per resource.

``ROUTER_MODULES`` is the include list of :func:`app.main.create_app`. Modules of later
features (jobs, review queue) are listed already and included once they exist, so adding
one needs no edit here.
"""

from __future__ import annotations

import importlib
import importlib.util

from fastapi import APIRouter

ROUTER_MODULES: tuple[str, ...] = (
    "health",
    "projects",
    "sequences",
    "frames",
    "pseudo_labels",
    "models",
    "admin",
    "jobs",
    "review",
    "viewer",
    "ui",
)


# Served at the root, not under /api/v1: probes and scrapers expect /healthz, /metrics;
# the review page lives at /ui.
ROOT_LEVEL = frozenset({"health", "ui"})


def routers(api_prefix: str) -> list[tuple[APIRouter, str]]:
    """``(router, prefix)`` of every module in :data:`ROUTER_MODULES` that exists."""
    out: list[tuple[APIRouter, str]] = []
    for name in ROUTER_MODULES:
        full = f"{__name__}.{name}"
        if importlib.util.find_spec(full) is None:
            continue
        out.append((importlib.import_module(full).router, "" if name in ROOT_LEVEL else api_prefix))
    return out
