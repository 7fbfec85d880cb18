"""The one place where errors become HTTP responses, and where the OpenAPI document says so.

Every error answer, whoever raises it (a domain error, FastAPI's request validation, Starlette's
own 404/405, the body-size limit, a bug), is an RFC 9457 problem (:class:`api.schemas.Problem`,
``application/problem+json``); :func:`problems` documents the statuses an operation can answer.
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from api.schemas import FieldError, Problem
from workers.errors import (
    AuthenticationError,
    ConflictError,
    InvalidInputError,
    NotFoundError,
    PaampcError,
    PermissionDeniedError,
    ServiceBusyError,
)

log = logging.getLogger("paampc.api")

PROBLEM_MEDIA_TYPE = "application/problem+json"

KINDS: dict[int, tuple[str, str, str]] = {
    401: ("unauthorized", "Unauthorized", "no valid bearer token (header WWW-Authenticate: Bearer)"),
    403: ("forbidden", "Forbidden", "the token's scope does not allow this operation"),
    404: ("not-found", "Not found", "an id (in the path or the body) names nothing"),
    409: ("conflict", "Conflict", "the request contradicts the current state"),
    413: ("too-large", "Request body too large", "the request body is above the service's limit"),
    422: ("invalid-input", "Invalid input", "an input failed validation; errors names each field and why"),
    500: ("internal", "Internal error", "a fault of the service; the request may be retried"),
    503: (
        "busy",
        "Service busy",
        "the service's queue for this work is full, or its database does not answer; retry after Retry-After seconds",
    ),
}
"""status → (problem kind, title, what the status means in this API)."""

DATABASE_RETRY_AFTER_S = 5
"""Retry-After of a request that met the database down (a restart takes seconds)."""

MAX_LISTED_ERRORS = 20
"""Invalid fields an answer names; the detail counts the rest (a 1 MiB body can hold 60,000)."""
MAX_ECHO_CHARS = 200
"""Longest field name or reason an answer repeats (both may quote the input); detail: ten times this."""


def _clip(text: str, limit: int = MAX_ECHO_CHARS) -> str:
    return text if len(text) <= limit else f"{text[: limit - 1]}…"


def problem_response(
    status: int,
    detail: str,
    errors: list[FieldError] | None = None,
    headers: dict[str, str] | None = None,
    plain_http: bool = False,
) -> JSONResponse:
    """The problem answer for ``status``. ``plain_http``: a status that only means what HTTP
    says (an unknown path, a method not allowed), typed about:blank as RFC 9457 has it. What
    repeats the input is bounded: MAX_LISTED_ERRORS errors, each part MAX_ECHO_CHARS long."""
    if plain_http or status not in KINDS:
        kind, title = "about:blank", HTTPStatus(status).phrase
    else:
        slug, title, _ = KINDS[status]
        kind = f"urn:paampc:problem:{slug}"
    listed = [FieldError(field=_clip(e.field), reason=_clip(e.reason)) for e in (errors or [])[:MAX_LISTED_ERRORS]]
    detail = _clip(detail, 10 * MAX_ECHO_CHARS)
    body = Problem(type=kind, title=title, status=status, detail=detail, errors=listed)
    return JSONResponse(body.model_dump(), status_code=status, headers=headers, media_type=PROBLEM_MEDIA_TYPE)


def problems(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses`` entry of an operation (or router) that can answer ``statuses``."""
    return {status: {"model": Problem, "description": KINDS[status][2]} for status in statuses}


def _field(loc: tuple) -> str:
    # body fields are named bare ("samples"), as a user wrote them; query, path and header
    # parameters keep their place ("query.limit")
    return ".".join(str(p) for p in (loc[1:] if loc[:1] == ("body",) else loc))


HTTP_METHODS = ("DELETE", "GET", "HEAD", "OPTIONS", "PATCH", "POST", "PUT")


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app takes at the request's path (asked of the router, so
    that included routers and a root_path count as they do for the request itself)."""
    routes = request.app.router.routes
    return [
        method
        for method in HTTP_METHODS
        if any(route.matches({**request.scope, "method": method})[0] == Match.FULL for route in routes)
    ]


def _invalid(error: dict[str, Any]) -> FieldError:
    if error["type"] == "json_invalid":
        # FastAPI's loc is ("body", character offset): the body as a whole is refused, where
        return FieldError(
            field="", reason=f"the body is not valid JSON: {error['ctx']['error']} at character {error['loc'][-1]}"
        )
    return FieldError(field=_field(tuple(error["loc"])), reason=error["msg"])


def domain_response(exc: PaampcError) -> JSONResponse:
    """The answer to a domain error (workers.errors), wherever it is caught."""
    if isinstance(exc, InvalidInputError):
        return problem_response(422, str(exc), [FieldError(field=exc.field, reason=exc.reason)])
    if isinstance(exc, NotFoundError):
        return problem_response(404, str(exc))
    if isinstance(exc, AuthenticationError):
        return problem_response(401, exc.reason, headers={"WWW-Authenticate": "Bearer"})
    if isinstance(exc, PermissionDeniedError):
        return problem_response(403, str(exc))
    if isinstance(exc, ConflictError):
        return problem_response(409, str(exc))
    if isinstance(exc, ServiceBusyError):
        return problem_response(503, str(exc), headers={"Retry-After": str(exc.retry_after_s)})
    log.error("unmapped %s answered 500: %s", type(exc).__name__, exc)
    return problem_response(500, str(exc))


def install_error_handlers(app: FastAPI) -> None:
    """Every error of ``app`` answered as a problem, and documented so in its OpenAPI."""

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        found = exc.errors()
        errors = [_invalid(e) for e in found[:MAX_LISTED_ERRORS]]
        summary = "; ".join(f"{e.field}: {e.reason}" if e.field else e.reason for e in errors)
        more = f" (and {len(found) - len(errors)} more)" if len(found) > len(errors) else ""
        return problem_response(422, f"invalid input: {_clip(summary, 5 * MAX_ECHO_CHARS)}{more}", errors)

    @app.exception_handler(PaampcError)
    async def _paampc(_: Request, exc: PaampcError) -> JSONResponse:
        return domain_response(exc)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # Starlette's own answers: 404 for an unknown path, 405 for a method the path lacks
        if exc.status_code == 400:
            # FastAPI's "error parsing the body" (not JSON, not UTF-8): invalid input like any other
            return problem_response(422, f"invalid input: {exc.detail}", [FieldError(field="", reason=str(exc.detail))])
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            # Starlette's Allow names the first route of the path only; a path has one route per method
            headers["Allow"] = ", ".join(_allowed_methods(request))
        return problem_response(exc.status_code, str(exc.detail), headers=headers, plain_http=True)

    @app.exception_handler(OperationalError)
    @app.exception_handler(InterfaceError)
    @app.exception_handler(PoolTimeoutError)
    async def _database(_: Request, exc: Exception) -> JSONResponse:
        # the database went away (a restart, a network cut) or has no connection free: the same
        # request passes once it is back, so a retryable 503, not a 500 (/health/ready says why)
        log.warning("database unavailable: %s", str(getattr(exc, "orig", None) or exc).splitlines()[0])
        detail = "the database does not answer; retry later"
        return problem_response(503, detail, headers={"Retry-After": str(DATABASE_RETRY_AFTER_S)})

    @app.exception_handler(Exception)
    async def _bug(_: Request, exc: Exception) -> JSONResponse:
        # the traceback goes to the log (Starlette re-raises after this answer), not to the client
        return problem_response(500, f"unexpected {type(exc).__name__}; see the service's log")

    _document_problems(app)


def _document_problems(app: FastAPI) -> None:
    """Write every error response of the OpenAPI document as application/problem+json with the
    Problem schema, FastAPI's own 422 (HTTPValidationError) included, which is not what is sent."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = build()
        ref = {"$ref": "#/components/schemas/Problem"}
        for operations in doc.get("paths", {}).values():
            for operation in operations.values():
                for status, response in operation.get("responses", {}).items():
                    if status[:1] in "45":
                        response["content"] = {PROBLEM_MEDIA_TYPE: {"schema": ref}}
                        if status == "422":
                            response["description"] = KINDS[422][2]
        schemas = doc.get("components", {}).get("schemas", {})
        for unused in ("HTTPValidationError", "ValidationError"):
            schemas.pop(unused, None)
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]
