"""The service itself: health (open without a token) and the registered systems."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

import workers
from api.routes import Service
from api.schemas import HealthOut, SystemOut
from workers.systems import get_system, system_names

router = APIRouter(tags=["meta"])
open_router = APIRouter(tags=["meta"])
"""Operations that need no token, even with auth on."""


@open_router.get("/health", response_model=HealthOut)
def health() -> HealthOut:
    """Liveness and the code version."""
    return HealthOut(status="ok", version=workers.__version__)


@open_router.get("/health/live", response_model=HealthOut)
def live() -> HealthOut:
    """Liveness: the process answers HTTP (a restart helps only when this fails)."""
    return HealthOut(status="ok", version=workers.__version__)


@open_router.get(
    "/health/ready",
    response_model=HealthOut,
    responses={503: {"description": "not ready: the reasons, one a line, in detail"}},
)
def ready(service: Service) -> HealthOut | JSONResponse:
    """Readiness: the database answers, Ray is initialised where this process dispatches, and the
    scheduler thread runs where this process leads; else 503 with the reasons."""
    reasons = service.readiness()
    if reasons:
        body = {"status": "unavailable", "version": workers.__version__, "reasons": reasons}
        return JSONResponse(body, status_code=503)
    return HealthOut(status="ok", version=workers.__version__)


@router.get("/systems", response_model=list[SystemOut])
def list_systems() -> list[SystemOut]:
    """The registered systems with their states, inputs and MPC parameters."""
    return [SystemOut.model_validate(get_system(name).metadata()) for name in system_names()]
