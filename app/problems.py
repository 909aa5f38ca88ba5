"""RFC 9457 problem details: every error response is ``application/problem+json``.

Raise :class:`Problem` (or a helper below) anywhere in a request; the handlers installed by
:func:`install` turn it, FastAPI's validation errors, HTTP errors, data errors from
``models/`` and anything unexpected into ``{type, title, status, detail, instance, ...}``.
"""

from __future__ import annotations

import contextlib
import logging
import re
import unicodedata
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict
from sqlalchemy.exc import DataError as SqlDataError
from sqlalchemy.exc import IntegrityError
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.loop.errors import LoopError
from models.errors import DataError

PROBLEM_JSON = "application/problem+json"
TYPE_BASE = "https://concord.invalid/problems/"
log = logging.getLogger("concord.api")

_TITLES = {
    400: "Bad Request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not Found",
    405: "Method Not Allowed",
    409: "Conflict",
    411: "Length Required",
    413: "Content Too Large",
    415: "Unsupported Media Type",
    422: "Unprocessable Content",
    500: "Internal Server Error",
    503: "Service Unavailable",
}


class ProblemDoc(BaseModel):
    """The problem+json body (for the OpenAPI document); extra members may follow."""

    model_config = ConfigDict(extra="allow")
    type: str
    title: str
    status: int
    detail: str
    instance: str
    code: str
    member: str | None = None
    field: str | None = None
    reason: str | None = None
    errors: list[dict[str, Any]] | None = None


class Problem(Exception):  # noqa: N818 (RFC 9457 name)
    """An error with an HTTP status, a short machine code and a human detail.

    ``extra`` members (e.g. ``member``: the archive member at fault, ``errors``: a list of
    field errors) are added to the problem object as RFC 9457 extension members.
    """

    def __init__(
        self,
        status: int,
        code: str,
        detail: str,
        *,
        title: str | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.code = code
        self.detail = detail
        self.title = title or _TITLES.get(status, "Error")
        self.headers = headers or {}
        self.extra = extra


SHOWN_CHARS = 160  # longest name an error shows in full; longer ones keep both ends


def printable(text: str, limit: int = SHOWN_CHARS) -> str:
    """``text`` as printable, JSON-encodable characters, at most about ``limit`` long.

    Bytes that were not valid UTF-8 (Python's surrogate escapes, as in tar member names)
    show as ``\\xNN``, other control or unassigned characters as ``\\uNNNN``; a longer
    name keeps its start and end around ``...``.
    """
    out = []
    for ch in text:
        code = ord(ch)
        if 0xDC80 <= code <= 0xDCFF:
            out.append(f"\\x{code - 0xDC00:02x}")
        elif ch.isprintable() and unicodedata.category(ch) != "Cs":
            out.append(ch)
        else:
            out.append(f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}")
    shown = "".join(out)
    if len(shown) > limit:
        head = limit * 2 // 3
        shown = f"{shown[:head]}...{shown[-(limit - head - 3) :]}"
    return shown


def not_found(what: str, ident: object) -> Problem:
    return Problem(404, "not-found", f"{what} {ident} not found")


def conflict(detail: str, **extra: Any) -> Problem:
    return Problem(409, "conflict", detail, **extra)


def invalid(detail: str, **extra: Any) -> Problem:
    return Problem(422, "invalid", detail, **extra)


def _scrub(value: Any, hidden: tuple[str, ...]) -> Any:
    """``value`` with server paths in ``hidden`` replaced and every string encodable."""
    if isinstance(value, str):
        for path in hidden:
            value = value.replace(path, "<storage>")
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {_scrub(k, hidden): _scrub(v, hidden) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_scrub(v, hidden) for v in value]
    return value


def _server_paths(request: Request) -> tuple[str, ...]:
    """Folders of this server that no error may show (a last line of defence: the
    messages themselves name archive members and fields, never paths)."""
    app = request.scope.get("app")
    settings = getattr(app.state, "settings", None) if app is not None else None
    paths: set[str] = set()
    for attr in ("storage_dir", "data_dir", "blob_dir"):
        value = getattr(settings, attr, None) if settings is not None else None
        if value:
            if Path(value).is_absolute():
                paths.add(str(value))
            with contextlib.suppress(OSError):
                paths.add(str(Path(value).resolve()))
    # Longest first, so a folder inside another is replaced whole.
    return tuple(sorted((p for p in paths if len(p) > 1), key=len, reverse=True))


def problem_response(request: Request, problem: Problem) -> JSONResponse:
    """Render ``problem`` as problem+json for ``request``."""
    body: dict[str, Any] = {
        "type": TYPE_BASE + problem.code,
        "title": problem.title,
        "status": problem.status,
        "detail": problem.detail,
        "instance": request.url.path,
        "code": problem.code,
    }
    body.update(problem.extra)
    body = _scrub(body, _server_paths(request))
    return JSONResponse(
        body, status_code=problem.status, media_type=PROBLEM_JSON, headers=problem.headers
    )


def _field_name(loc: tuple[Any, ...] | list[Any]) -> str:
    return ".".join(str(p) for p in loc)


def allowed_methods(app: FastAPI, path: str) -> list[str]:
    """Every method the OpenAPI document serves at ``path`` (Starlette's own 405 names only
    the first matching route's methods, so ``Allow`` would miss a GET served by another)."""
    table: list[tuple[re.Pattern[str], list[str]]] | None = getattr(app.state, "allow_table", None)
    if table is None:
        table = [
            (
                re.compile("^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)) + "$"),
                sorted(m.upper() for m in ops if m in HTTP_METHODS),
            )
            for template, ops in app.openapi().get("paths", {}).items()
        ]
        app.state.allow_table = table
    return sorted({m for rx, methods in table if rx.match(path) for m in methods})


HTTP_METHODS = frozenset({"get", "put", "post", "delete", "options", "head", "patch", "trace"})


def install(app: FastAPI) -> None:
    """Register the problem+json exception handlers on ``app``."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(request, exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        raw = exc.errors()
        errors = [
            {"field": _field_name(e.get("loc", ())), "reason": str(e.get("msg", "invalid"))}
            for e in raw
        ]
        detail = "; ".join(f"{e['field']}: {e['reason']}" for e in errors) or "invalid request"
        # 'validation': the request breaks a rule its OpenAPI schema states; 'invalid': only a
        # check the schema cannot state failed (a validator's ValueError, e.g. a cron range 5-3).
        code = (
            "invalid" if raw and all(e.get("type") == "value_error" for e in raw) else "validation"
        )
        extra: dict[str, Any] = {"errors": errors}
        if raw:
            loc = list(raw[0].get("loc", ()))
            extra["field"] = _field_name(
                loc[1:]
                if loc[:1] in (["body"], ["query"], ["header"], ["path"]) and len(loc) > 1
                else loc
            )
        return problem_response(request, Problem(422, code, detail, **extra))

    @app.exception_handler(405)
    async def _method(request: Request, exc: Exception) -> JSONResponse:
        allowed = allowed_methods(app, request.url.path) or sorted(
            m.strip() for m in (getattr(exc, "headers", None) or {}).get("Allow", "").split(",")
        )
        detail = f"{request.method} is not served here; allowed: {', '.join(allowed)}"
        return problem_response(
            request,
            Problem(405, "method-not-allowed", detail, headers={"Allow": ", ".join(allowed)}),
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        headers = dict(exc.headers or {})
        return problem_response(request, Problem(exc.status_code, "http", detail, headers=headers))

    @app.exception_handler(LoopError)
    async def _loop(request: Request, exc: LoopError) -> JSONResponse:
        problem = Problem(exc.http_status, exc.code, exc.detail, **exc.extra)
        return problem_response(request, problem)

    @app.exception_handler(DataError)
    async def _data(request: Request, exc: DataError) -> JSONResponse:
        return problem_response(
            request, Problem(422, exc.code, str(exc), member=exc.path, reason=exc.reason)
        )

    @app.exception_handler(SqlDataError)
    async def _sql_data(request: Request, exc: SqlDataError) -> JSONResponse:
        # Values the database rejects (out-of-range numbers, bad bytes) are client errors.
        return problem_response(request, Problem(400, "bad-value", "a value is out of range"))

    @app.exception_handler(IntegrityError)
    async def _integrity(request: Request, exc: IntegrityError) -> JSONResponse:
        # A uniqueness race the handler's own check could not see (e.g. two equal names).
        return problem_response(
            request, Problem(409, "conflict", "conflicts with a concurrent change; retry")
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(request, Problem(500, "internal", "internal server error"))
