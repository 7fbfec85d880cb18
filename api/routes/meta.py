"""The service itself: health (open without a token) and the registered systems."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

import workers
from workers.systems import get_system, system_names

router = APIRouter(tags=["meta"])


@router.get("/health")
def health() -> dict[str, str]:
    """Liveness and the code version."""
    return {"status": "ok", "version": workers.__version__}


@router.get("/systems")
def systems() -> list[dict[str, Any]]:
    """The registered systems with their states, inputs and MPC parameters."""
    return [get_system(name).metadata() for name in system_names()]
