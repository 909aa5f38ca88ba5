"""Errors of the loop's decisions, free of HTTP: the API turns each into problem+json
(:func:`app.problems.install`) with the status its class names; the worker records it as
the job's error."""

from __future__ import annotations

from typing import Any


class LoopError(Exception):
    """A refused operation: ``code`` is the short machine name, ``extra`` names the thing."""

    http_status = 400
    code = "bad-request"

    def __init__(self, detail: str, *, code: str | None = None, **extra: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        if code is not None:
            self.code = code
        self.extra = extra


class NotFoundError(LoopError):
    http_status = 404
    code = "not-found"

    def __init__(self, what: str, ident: object) -> None:
        super().__init__(f"{what} {ident} not found")


class ConflictError(LoopError):
    """The thing is in a state that forbids this (decided, leased by another, finished)."""

    http_status = 409
    code = "conflict"


class InvalidError(LoopError):
    """The input is well-formed but wrong (a label file of the wrong length)."""

    http_status = 422
    code = "invalid"
