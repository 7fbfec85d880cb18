"""The FastAPI application: the resources of api.routes under /api/v1, OpenAPI at /docs, the
dashboard at /."""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

import workers
from api.auth import authorize, install_body_limit
from api.errors import install_error_handlers, problems
from api.routes import datasets, jobs, meta, models, studies, trainings
from services.service import ServiceSettings, SynthesisService

STATIC_DIR = Path(__file__).parent / "static"

MAX_BODY_BYTES = 1 << 20
"""Largest request body accepted (1 MiB): every legitimate body is a few kB."""


def create_app(
    settings: ServiceSettings | None = None, service: SynthesisService | None = None, auth_required: bool = False
) -> FastAPI:
    """The app; it owns a service built from ``settings`` unless one is handed in. With
    ``auth_required`` every API call but /health needs a bearer token (see api.auth)."""
    owned = service is None

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.service = service or SynthesisService(settings or ServiceSettings())
        try:
            yield
        finally:
            if owned:
                app.state.service.close()

    app = FastAPI(
        title="paampc",
        version=workers.__version__,
        lifespan=lifespan,
        description="Parameter-adaptive approximate MPC: synthesis, training and tuning.",
    )
    app.state.auth_required = auth_required
    install_error_handlers(app)
    install_body_limit(app, MAX_BODY_BYTES)
    # every operation may meet the body limit, a fault, and (with auth on) a refused token
    api = APIRouter(prefix="/api/v1", dependencies=[Depends(authorize)], responses=problems(401, 403, 413, 500))
    for resource in (jobs, datasets, trainings, models, studies, meta):
        api.include_router(resource.router)
    app.include_router(api)

    # the dashboard: static files, no build step; it reads the same /api/v1 as every client
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    return app
