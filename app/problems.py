"""RFC 9457 problem details: every error response is ``application/problem+json``.

Raise :class:`Problem` (or a helper below) anywhere in a request; the handlers installed by
:func:`install` turn it, FastAPI's validation errors, HTTP errors, data errors from
``models/`` and anything unexpected into ``{type, title, status, detail, instance, ...}``.
"""

from __future__ import annotations

import logging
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


def not_found(what: str, ident: object) -> Problem:
    return Problem(404, "not-found", f"{what} {ident} not found")


def conflict(detail: str, **extra: Any) -> Problem:
    return Problem(409, "conflict", detail, **extra)


def invalid(detail: str, **extra: Any) -> Problem:
    return Problem(422, "invalid", detail, **extra)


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
    return JSONResponse(
        body, status_code=problem.status, media_type=PROBLEM_JSON, headers=problem.headers
    )


def _field_name(loc: tuple[Any, ...] | list[Any]) -> str:
    return ".".join(str(p) for p in loc)


def install(app: FastAPI) -> None:
    """Register the problem+json exception handlers on ``app``."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(request, exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {"field": _field_name(e.get("loc", ())), "reason": str(e.get("msg", "invalid"))}
            for e in exc.errors()
        ]
        detail = "; ".join(f"{e['field']}: {e['reason']}" for e in errors) or "invalid request"
        return problem_response(request, Problem(422, "validation", detail, errors=errors))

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
