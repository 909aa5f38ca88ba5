"""A size cap on JSON request bodies (uploads have their own, larger limits).

FastAPI reads a whole JSON body into memory before validating it, so without a cap one
request could make the server buffer gigabytes. This ASGI middleware reads JSON bodies
(``application/json``, ``*+json``, or no content type, which FastAPI also parses as JSON)
itself, up to ``limit`` bytes, and answers 413 problem+json past it: up front when
``Content-Length`` says so, else as soon as the streamed bytes pass the limit. Archive and
multipart uploads pass through untouched.
"""

from __future__ import annotations

from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.problems import problem_response
from app.upload import too_large


def _is_json(headers: dict[bytes, bytes]) -> bool:
    base = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
    return base in (b"", b"application/json") or base.endswith(b"+json")


class JsonBodyLimit:
    """Reject JSON request bodies over ``limit`` bytes with 413 (RFC 9457)."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        if not _is_json(headers):
            await self.app(scope, receive, send)
            return
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._too_large(scope, receive, send, f"{int(declared)} bytes")
            return
        # Buffer the body (FastAPI would anyway) while counting, then replay it.
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.limit:
                await self._too_large(scope, receive, send, f"over {self.limit} bytes")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: wait for the disconnect

        await self.app(scope, replay, send)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send, size: str) -> None:
        problem = too_large(
            f"JSON body of {size} exceeds the limit of {self.limit} bytes (CONCORD_MAX_JSON_BYTES)",
            headers={"Connection": "close"},  # the rest of the body is not read
            field="body",
        )
        await problem_response(Request(scope), problem)(scope, receive, send)
