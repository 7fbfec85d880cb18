"""Bearer-token access control for the API, and the request-size limit.

With auth on, every /api/v1 call but /health needs ``Authorization: Bearer <token>``. An admin
token may do everything; a robot token may only ask and tell on its own study. Which token an
operation needs is declared where the app includes its router (api.app), as a FastAPI security
dependency, so the OpenAPI document says it; the study a robot token is bound to is compared
with the route's ``study_id`` parameter, never with the URL, so a proxy's prefix (root_path)
changes nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException as StarletteHTTPException

from api.errors import domain_response, problem_response
from services.models import TokenRow
from workers.errors import AuthenticationError, PaampcError, PermissionDeniedError

bearer = HTTPBearer(
    auto_error=False,
    scheme_name="bearer",
    description="A token from `paampc token create`: scope admin for every operation, scope robot for ask and "
    "tell on the one study it is bound to (the operations list the scope they need).",
)
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


def _token(request: Request, credentials: HTTPAuthorizationCredentials | None) -> TokenRow:
    """The stored token of the request; 401 without a valid one."""
    if credentials is None or not credentials.credentials.strip():
        raise AuthenticationError("missing bearer token")
    row = request.app.state.service.tokens.verify(credentials.credentials.strip())
    if row is None:
        raise AuthenticationError("unknown or revoked token")
    return row


def require_admin(request: Request, credentials: Credentials) -> None:
    """Security dependency of every operation but ask and tell: an admin token."""
    if _token(request, credentials).scope != "admin":
        raise PermissionDeniedError("robot", "may only ask and tell")


def require_study_token(request: Request, credentials: Credentials) -> None:
    """Security dependency of ask and tell: an admin token, or a robot token of the route's study."""
    row = _token(request, credentials)
    study = request.path_params["study_id"]
    if row.scope != "admin" and row.study_id != study:
        raise PermissionDeniedError("robot", f"is bound to study {row.study_id}, not {study}")


Requirement = Callable[[Request, HTTPAuthorizationCredentials | None], None]


def install_auth_first(app: FastAPI, requirements: dict[Callable, Requirement]) -> None:
    """A body that cannot be read answered only after its operation's token check
    (``requirements``: endpoint → its security dependency). FastAPI parses the body before it
    solves any dependency, so a malformed one was answered 422 to a caller without a token."""
    unreadable = {
        RequestValidationError: lambda exc: any(e["type"] == "json_invalid" for e in exc.errors()),
        StarletteHTTPException: lambda exc: exc.status_code == 400,  # FastAPI's "error parsing the body"
    }
    for kind, applies in unreadable.items():
        app.add_exception_handler(kind, _checked_first(app.exception_handlers[kind], applies, requirements))


def _checked_first(answer, applies: Callable[[Exception], bool], requirements: dict[Callable, Requirement]):
    async def handler(request: Request, exc: Exception):
        requirement = requirements.get(request.scope.get("endpoint"))
        if requirement is not None and applies(exc):
            try:
                requirement(request, await bearer(request))
            except PaampcError as refused:
                return domain_response(refused)
        return await answer(request, exc)

    return handler


def install_body_limit(app: FastAPI, max_bytes: int) -> None:
    """413 for request bodies above ``max_bytes``: by the declared length, or, for a body sent
    without one (chunked), by what arrives (Starlette replays a body read here downstream)."""
    detail = f"request bodies are limited to {max_bytes} bytes"

    @app.middleware("http")
    async def _limit(request: Request, call_next):
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > max_bytes:
            return problem_response(413, detail)
        if declared is None and request.method in ("POST", "PUT", "PATCH") and len(await request.body()) > max_bytes:
            return problem_response(413, detail)
        return await call_next(request)
