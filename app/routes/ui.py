"""The review page: static files of ``app/ui/`` (package data) at ``/ui``; ``/`` redirects.

The page needs no key to load (it asks for one); every call it makes goes to ``/api/v1``
with the key header, whose name it reads from ``/ui/config.json``. Nothing is fetched from
another origin, and the Content-Security-Policy says so to the browser.
"""

from __future__ import annotations

from importlib import resources
from pathlib import PurePosixPath
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response

from app.problems import not_found

router = APIRouter(include_in_schema=False)

MEDIA = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".json": "application/json",
}
# Same origin only: the page works offline and cannot leak the key to another host.
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)


def _asset(name: str) -> bytes | None:
    """Bytes of ``app/ui/<name>``; ``None`` for anything outside the folder or missing."""
    parts = PurePosixPath(name).parts
    if not parts or any(p in ("..", ".") or p.startswith(".") for p in parts):
        return None
    node = resources.files("app.ui")
    for p in parts:
        node = node.joinpath(p)
    return node.read_bytes() if node.is_file() else None


def _serve(name: str) -> Response:
    data = _asset(name)
    suffix = PurePosixPath(name).suffix
    if data is None or suffix not in MEDIA:
        raise not_found("page file", name)
    headers = {"Content-Security-Policy": CSP, "Cache-Control": "no-cache"}
    return Response(data, media_type=MEDIA[suffix], headers=headers)


@router.get("/")
def root() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=307)


@router.get("/ui")
def ui_no_slash() -> RedirectResponse:
    return RedirectResponse("/ui/", status_code=307)


@router.get("/ui/")
def ui_index() -> Response:
    return _serve("index.html")


@router.get("/ui/config.json")
def ui_config(request: Request) -> dict[str, Any]:
    """What the page must know before the reviewer signs in: the key header's name."""
    settings = request.app.state.settings
    return {"api_key_header": settings.api_key_header}


@router.get("/ui/{path:path}")
def ui_file(path: str) -> Response:
    return _serve(path)
