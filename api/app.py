"""The FastAPI application: the resources of api.routes under /api/v1, OpenAPI at /docs, the
dashboard at /, Prometheus metrics at /metrics."""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, FastAPI, Security
from fastapi.responses import FileResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles

import workers
from api.auth import install_auth_first, install_body_limit, require_admin, require_study_token
from api.errors import install_error_handlers, problems
from api.metrics import install_metrics
from api.routes import campaigns, datasets, jobs, meta, models, studies, trainings
from services.service import ServiceSettings, SynthesisService

STATIC_DIR = Path(__file__).parent / "static"

MAX_BODY_BYTES = 1 << 20
"""Largest request body accepted (1 MiB): every legitimate body is a few kB."""


def operation_id(route: APIRoute) -> str:
    """The operationId of a route: its function's name in camelCase (create_job → createJob),
    the name a generated client gives the method."""
    first, *rest = route.name.split("_")
    return first + "".join(word.capitalize() for word in rest)


def create_app(
    settings: ServiceSettings | None = None, service: SynthesisService | None = None, auth_required: bool = False
) -> FastAPI:
    """The app; it owns a service built from ``settings`` unless one is handed in. With
    ``auth_required`` every API call but /health needs a bearer token (see api.auth), and the
    OpenAPI document says which; without, it declares no security, as none is checked."""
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
        description="Parameter-adaptive approximate MPC: synthesis, training and tuning. Every error is an "
        "RFC 9457 problem (application/problem+json).",
        generate_unique_id_function=operation_id,
    )
    install_error_handlers(app)
    install_body_limit(app, MAX_BODY_BYTES)
    install_metrics(app)
    # every operation may meet the body limit and a fault; with auth on, a refused token
    api = APIRouter(prefix="/api/v1", responses=problems(413, 500))
    api.include_router(meta.open_router)
    guarded = [
        (resource.router, require_admin) for resource in (jobs, datasets, trainings, models, campaigns, studies, meta)
    ]
    protected = [*guarded, (studies.robot_router, require_study_token)]
    for router, requirement in protected:
        if auth_required:
            scope = "admin" if requirement is require_admin else "robot"
            api.include_router(
                router, dependencies=[Security(requirement, scopes=[scope])], responses=problems(401, 403)
            )
        else:
            api.include_router(router)
    app.include_router(api)
    if auth_required:
        install_auth_first(app, {r.endpoint: need for router, need in protected for r in router.routes})

    # the dashboard: static files, no build step; it reads the same /api/v1 as every client
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    return app
