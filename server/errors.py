"""One place that turns every failure into a JSON error with the right status code.

Every error body has the same shape (``ErrorBody`` in ``server.schemas``)::

    {"code": "invalid", "message": "gains.kp: Input should be ...", "field": "gains.kp",
     "errors": [...], "holder": null}

- ``LoopCommandError``: conflict → 409, invalid → 422 (naming the field), not_found → 404;
- ``LeaseError``: unauthorized → 401, forbidden → 403, conflict → 409 (naming the holder);
- ``LabError``: the server's own domain errors, carrying their status;
- request validation (pydantic, malformed JSON, NaN/inf) → 422 naming the first bad field;
- HTTP errors from routing (unknown path, wrong method) keep their status;
- bodies over the configured size → 413, before the body is read (``BodyLimitMiddleware``).

No request should produce a 500; if one does anyway, the catch-all still answers JSON and the
control loop is never involved.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from controlcore.loop import LoopCommandError

__all__ = [
    "LeaseError",
    "LabError",
    "install_error_handlers",
    "BodyLimitMiddleware",
    "error_body",
    "field_of",
]


class LeaseError(Exception):
    """A lease rule was broken.

    ``code``: ``"conflict"`` (someone else holds it, 409), ``"unauthorized"`` (no token, 401),
    ``"forbidden"`` (a token that is not the current lease, 403).
    """

    def __init__(self, code: str, message: str, holder: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.holder = holder


log = logging.getLogger("flexlab.server")

_LOOP_STATUS = {"conflict": 409, "invalid": 422, "not_found": 404}
_LEASE_STATUS = {"unauthorized": 401, "forbidden": 403, "conflict": 409}


class LabError(Exception):
    """A refusal by the server itself (not the loop): carries its HTTP status."""

    def __init__(
        self, status: int, code: str, message: str, field: str | None = None, **extra: Any
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.extra = extra


def error_body(
    code: str,
    message: str,
    field: str | None = None,
    errors: list[dict[str, Any]] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The JSON body of every error response."""
    body: dict[str, Any] = {"code": code, "message": message, "field": field}
    if errors is not None:
        body["errors"] = errors
    body.update(extra)
    return body


def field_of(err: dict[str, Any], union_tags: frozenset[str] = frozenset()) -> str:
    """The dotted field a validation error is about.

    ``("body", "gains", "kp")`` → ``"gains.kp"``; query/path parameters keep their name; the
    tags pydantic inserts for discriminated unions (``("body", "step", "amplitude")``) are
    dropped, and an unknown tag names the discriminator itself (``"name"``, ``"kind"``).
    """
    loc = list(err.get("loc", ()))
    if loc and loc[0] in ("body", "query", "path", "header", "cookie"):
        loc = loc[1:]
    parts = [
        str(p)
        for k, p in enumerate(loc)
        if not (isinstance(p, str) and p in union_tags and k < len(loc) - 1)
        and not str(p).startswith("function-")
    ]
    if err.get("type") == "json_invalid":
        return "body"
    if err.get("type") in ("union_tag_invalid", "union_tag_not_found"):
        tag = str((err.get("ctx") or {}).get("discriminator", "")).strip("'\"")
        if tag:
            parts.append(tag)
    return ".".join(parts) or "body"


def _plain(value: Any) -> Any:
    """A JSON-safe copy of a validation error's input/ctx (NaN/inf as strings, bytes cut)."""
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else repr(value)
    if isinstance(value, bytes):
        return value[:200].decode("utf-8", "replace")
    if isinstance(value, str):
        return value[:200]
    if isinstance(value, int | bool) or value is None:
        return value
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in list(value.items())[:20]}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in list(value)[:20]]
    return str(value)[:200]


def _validation_response(exc: RequestValidationError, union_tags: frozenset[str]) -> JSONResponse:
    errors = []
    for err in exc.errors():
        loc = err.get("loc", ())
        errors.append(
            {
                "field": field_of(err, union_tags),
                "loc": [_plain(p) for p in loc],
                "type": err.get("type", ""),
                "msg": err.get("msg", ""),
                "input": _plain(err.get("input")),
            }
        )
    first = errors[0] if errors else {"field": "body", "msg": "invalid request"}
    message = f"{first['field']}: {first['msg']}"
    return JSONResponse(error_body("invalid", message, first["field"], errors), status_code=422)


def install_error_handlers(app: FastAPI, *, union_tags: Iterable[str] = ()) -> None:
    """Register the handlers above on ``app``; ``union_tags`` are the discriminated unions'
    tag values (dropped from error locations)."""
    tags = frozenset(union_tags)

    @app.exception_handler(LoopCommandError)
    async def _loop_error(request: Request, exc: LoopCommandError) -> JSONResponse:
        if not request.app.state.lab.status.alive:  # the loop died under the command
            return JSONResponse(
                error_body("loop_down", f"the control loop is down: {exc.message}"),
                status_code=503,
                headers={"Retry-After": "1"},
            )
        status = _LOOP_STATUS.get(exc.code, 409)
        return JSONResponse(error_body(exc.code, exc.message, exc.field), status_code=status)

    @app.exception_handler(LeaseError)
    async def _lease_error(request: Request, exc: LeaseError) -> JSONResponse:
        status = _LEASE_STATUS.get(exc.code, 403)
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        return JSONResponse(
            error_body(exc.code, exc.message, "authorization", holder=exc.holder),
            status_code=status,
            headers=headers,
        )

    @app.exception_handler(LabError)
    async def _lab_error(request: Request, exc: LabError) -> JSONResponse:
        headers = {"Retry-After": "1"} if exc.status == 503 else None
        wait = exc.extra.get("retry_after_s")
        if isinstance(wait, int | float) and wait >= 0:  # 429 and blocks: when to try again
            headers = {"Retry-After": str(max(1, math.ceil(wait)))}
        return JSONResponse(
            error_body(exc.code, exc.message, exc.field, **exc.extra),
            status_code=exc.status,
            headers=headers,
        )

    @app.exception_handler(RequestValidationError)
    async def _request_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _validation_response(exc, tags)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed", 413: "too_large"}.get(
            exc.status_code, "http_error"
        )
        return JSONResponse(
            error_body(code, str(exc.detail)),
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return JSONResponse(
            error_body("internal", f"unexpected {type(exc).__name__}; see the server log"),
            status_code=500,
        )


class BodyLimitMiddleware:
    """Pure ASGI middleware: answer 413 to bodies over ``max_bytes`` without buffering them.

    A declared ``Content-Length`` over the limit is refused before reading; a chunked body is
    counted as it arrives and refused as soon as it crosses the limit.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                break
        if declared is not None and (declared < 0 or declared > self.max_bytes):
            await self._refuse(send, declared)
            return
        if declared is not None:
            await self.app(scope, receive, send)
            return
        # No length given (chunked): read it here, bounded, then replay it to the app.
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse(send, size)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send: Send, size: int) -> None:
        payload = json.dumps(
            error_body(
                "too_large",
                f"request body over the limit of {self.max_bytes} bytes",
                "body",
                limit_bytes=self.max_bytes,
            )
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(payload)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": payload})
