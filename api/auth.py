"""Bearer-token access control for the API, and the request-size limit.

With auth on, every /api/v1 call but /health needs ``Authorization: Bearer <token>``. An admin
token may do everything; a robot token may only ask and tell on its own study.
"""

from __future__ import annotations

import re

from fastapi import FastAPI, Request

from api.errors import problem_response
from workers.errors import AuthenticationError, PermissionDeniedError

ROBOT_CALL = re.compile(r"^/api/v1/studies/(?P<study>[^/]+)/(ask|trials/[^/]+/tell)$")
OPEN_PATHS = frozenset({"/api/v1/health"})


def authorize(request: Request) -> None:
    """Router dependency: raises 401/403 errors unless the request may proceed."""
    app = request.app
    if not getattr(app.state, "auth_required", False) or request.url.path in OPEN_PATHS:
        return
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise AuthenticationError("missing bearer token")
    row = app.state.service.tokens.verify(token.strip())
    if row is None:
        raise AuthenticationError("unknown or revoked token")
    if row.scope == "admin":
        return
    match = ROBOT_CALL.match(request.url.path)
    if match is None or request.method != "POST":
        raise PermissionDeniedError("robot", "may only ask and tell")
    if match["study"] != row.study_id:
        raise PermissionDeniedError("robot", f"is bound to study {row.study_id}, not {match['study']}")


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
