"""The one place where domain errors become HTTP responses."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from workers.errors import (
    AuthenticationError,
    ConflictError,
    InvalidInputError,
    NotFoundError,
    PaampcError,
    PermissionDeniedError,
)


def _body(error: str, detail) -> dict:
    return {"error": error, "detail": detail}


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        detail = [
            {"field": ".".join(str(p) for p in e["loc"] if p != "body"), "reason": e["msg"], "type": e["type"]}
            for e in exc.errors()
        ]
        return JSONResponse(_body("invalid_input", detail), status_code=422)

    @app.exception_handler(PaampcError)
    async def _domain(_: Request, exc: PaampcError) -> JSONResponse:
        if isinstance(exc, InvalidInputError):
            return JSONResponse(_body("invalid_input", [{"field": exc.field, "reason": exc.reason}]), 422)
        if isinstance(exc, NotFoundError):
            return JSONResponse(_body("not_found", f"{exc.kind} {exc.id!r} not found"), 404)
        if isinstance(exc, AuthenticationError):
            return JSONResponse(_body("unauthorized", exc.reason), 401, headers={"WWW-Authenticate": "Bearer"})
        if isinstance(exc, PermissionDeniedError):
            return JSONResponse(_body("forbidden", str(exc)), 403)
        if isinstance(exc, ConflictError):
            return JSONResponse(_body("conflict", str(exc)), 409)
        return JSONResponse(_body("error", str(exc)), 500)
