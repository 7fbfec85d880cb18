"""The service itself: health (open without a token) and the registered systems."""

from __future__ import annotations

from fastapi import APIRouter

import workers
from api.schemas import HealthOut, SystemOut
from workers.systems import get_system, system_names

router = APIRouter(tags=["meta"])
open_router = APIRouter(tags=["meta"])
"""Operations that need no token, even with auth on."""


@open_router.get("/health", response_model=HealthOut)
def health() -> HealthOut:
    """Liveness and the code version."""
    return HealthOut(status="ok", version=workers.__version__)


@router.get("/systems", response_model=list[SystemOut])
def list_systems() -> list[SystemOut]:
    """The registered systems with their states, inputs and MPC parameters."""
    return [SystemOut.model_validate(get_system(name).metadata()) for name in system_names()]
