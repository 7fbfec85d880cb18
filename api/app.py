"""The FastAPI application: jobs and datasets under /api/v1, OpenAPI at /docs."""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Header, Query, Request, Response
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

import workers
from api.auth import authorize, install_body_limit
from api.errors import install_error_handlers
from api.routes_tuning import router as tuning_router
from api.schemas import (
    DatasetOut,
    ErrorOut,
    JobCreate,
    JobOut,
    JobPage,
    JobStateName,
    ModelOut,
    TrainingCreate,
    TrainingOut,
)
from services.job_store import as_utc
from services.model_store import load_model_description
from services.models import JobRow
from services.service import ServiceSettings, SynthesisService
from workers.systems import get_system, system_names

ERRORS = {404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 422: {"model": ErrorOut}}


def get_service(request: Request) -> SynthesisService:
    return request.app.state.service


Service = Annotated[SynthesisService, Depends(get_service)]


def job_out(service: SynthesisService, job: JobRow, with_shards: bool = False) -> JobOut:
    shards = service.jobs.shards(job.id)
    progress = service.jobs.progress(job, shards)
    return JobOut(
        id=job.id,
        state=job.state,  # type: ignore[arg-type]
        system=job.system,
        samples=job.samples,
        shard_size=job.shard_size,
        seed=job.seed,
        check_fraction=job.check_fraction,
        sampling=job.sampling,
        rollout_steps=job.rollout_steps,
        policy_model=job.policy_model,
        priority=job.priority,
        region=job.region,
        options=job.options or {},
        error=job.error,
        cancel_requested=job.cancel_requested,
        created_at=as_utc(job.created_at),
        started_at=job.started_at and as_utc(job.started_at),
        finished_at=job.finished_at and as_utc(job.finished_at),
        dataset_id=job.id,
        progress=progress.__dict__,
        shards=[
            {
                "index": sh.index,
                "state": sh.state,
                "attempts": sh.attempts,
                "n_samples": sh.n_samples,
                "n_rows": sh.n_rows,
                "accepted": sh.accepted,
                "last_error": sh.last_error,
                "node_id": sh.node_id,
                "status_counts": sh.status_counts or {},
            }
            for sh in shards
        ]
        if with_shards
        else None,
    )


jobs = APIRouter(prefix="/jobs", tags=["jobs"], responses=ERRORS)


@jobs.post("", status_code=201, response_model=JobOut)
def submit_job(
    body: JobCreate,
    service: Service,
    response: Response,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> JobOut:
    """Queue a synthesis job. With an ``Idempotency-Key`` a repeat returns the first job (200)."""
    job, created = service.jobs.create_job(
        service.job_spec(body.store_spec()), str(service.store_root), idempotency_key
    )
    if not created:
        response.status_code = 200
    response.headers["Location"] = f"/api/v1/jobs/{job.id}"
    return job_out(service, job)


@jobs.get("", response_model=JobPage)
def list_jobs(
    service: Service,
    state: JobStateName | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> JobPage:
    rows, total = service.jobs.list_jobs(state, limit, offset)
    return JobPage(items=[job_out(service, j) for j in rows], total=total, limit=limit, offset=offset)


@jobs.get("/{job_id}", response_model=JobOut)
def get_job(job_id: str, service: Service) -> JobOut:
    return job_out(service, service.jobs.get_job(job_id), with_shards=True)


@jobs.post("/{job_id}/cancel", response_model=JobOut)
def cancel_job(job_id: str, service: Service) -> JobOut:
    """Cancel a queued or running job; running shards stop between samples, committed
    shards stay readable. A finished job gives 409."""
    return job_out(service, service.cancel_job(job_id), with_shards=True)


datasets = APIRouter(prefix="/datasets", tags=["datasets"], responses=ERRORS)


@datasets.get("/{dataset_id}", response_model=DatasetOut)
def get_dataset(dataset_id: str, service: Service) -> DatasetOut:
    return DatasetOut(**service.dataset_summary(dataset_id))


@datasets.get("/{dataset_id}/histograms")
def get_dataset_histograms(
    dataset_id: str, service: Service, bins: Annotated[int, Query(ge=2, le=200)] = 20
) -> dict[str, Any]:
    """Histograms of the sampled states (all rows) and of IPOPT iterations and solve time (ok rows)."""
    return service.dataset_histograms(dataset_id, bins)


@datasets.get("/{dataset_id}/shards/{index}", response_class=FileResponse)
def download_shard(dataset_id: str, index: int, service: Service) -> FileResponse:
    """The committed Parquet file of one shard."""
    path = service.shard_file(dataset_id, index)
    return FileResponse(path, media_type="application/vnd.apache.parquet", filename=path.name)


trainings = APIRouter(prefix="/trainings", tags=["trainings"], responses=ERRORS)


def training_out(service: SynthesisService, row) -> TrainingOut:
    return TrainingOut(
        id=row.id,
        dataset_id=row.dataset_id,
        state=row.state,
        attempts=row.attempts,
        error=row.error,
        model_id=row.model_id,
        rounds=row.rounds,
        shards_used=row.shards_used,
        options=row.options,
        cancel_requested=row.cancel_requested,
        created_at=as_utc(row.created_at),
        started_at=row.started_at and as_utc(row.started_at),
        finished_at=row.finished_at and as_utc(row.finished_at),
        progress=service.trainings.progress(row),
    )


@trainings.post("", status_code=201, response_model=TrainingOut)
def submit_training(
    body: TrainingCreate,
    service: Service,
    response: Response,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> TrainingOut:
    """Queue a training on a dataset with at least one finished shard (else 409)."""
    row, created = service.trainings.create(body.model_dump(), service.models_root, idempotency_key)
    if not created:
        response.status_code = 200
    return training_out(service, row)


@trainings.get("", response_model=list[TrainingOut])
def list_trainings(
    service: Service, limit: Annotated[int, Query(ge=1, le=500)] = 50, offset: Annotated[int, Query(ge=0)] = 0
) -> list[TrainingOut]:
    return [training_out(service, r) for r in service.trainings.list(limit, offset)[0]]


@trainings.get("/{training_id}", response_model=TrainingOut)
def get_training(training_id: str, service: Service) -> TrainingOut:
    return training_out(service, service.trainings.get(training_id))


@trainings.post("/{training_id}/cancel", response_model=TrainingOut)
def cancel_training(training_id: str, service: Service) -> TrainingOut:
    return training_out(service, service.trainings.request_cancel(training_id))


models = APIRouter(prefix="/models", tags=["models"], responses=ERRORS)


def model_out(service: SynthesisService, row) -> ModelOut:
    desc = load_model_description(Path(row.path))
    return ModelOut(
        id=row.id,
        training_id=row.training_id,
        dataset_id=row.dataset_id,
        system=row.system,
        created_at=as_utc(row.created_at),
        metrics=row.metrics,
        validation=row.validation,
        parameter_names=desc["parameter_names"],
        theta_nominal=desc["theta_nominal"],
        normalisation=desc["normalisation"],
        provenance=desc.get("provenance", {}),
        artifacts={fmt: f"/api/v1/models/{row.id}/artifacts/{fmt}" for fmt in service.ARTIFACTS},
    )


@models.get("", response_model=list[ModelOut])
def list_models(
    service: Service, limit: Annotated[int, Query(ge=1, le=500)] = 50, offset: Annotated[int, Query(ge=0)] = 0
) -> list[ModelOut]:
    return [model_out(service, m) for m in service.trainings.list_models(limit, offset)[0]]


@models.get("/{model_id}", response_model=ModelOut)
def get_model(model_id: str, service: Service) -> ModelOut:
    return model_out(service, service.trainings.get_model(model_id))


@models.get("/{model_id}/history")
def get_model_history(model_id: str, service: Service) -> list[dict[str, Any]]:
    """Training curves: one record per epoch and network (network, epoch, train_loss, val_loss)."""
    return service.model_history(model_id)


@models.get("/{model_id}/artifacts/{fmt}", response_class=FileResponse)
def get_artifact(model_id: str, fmt: str, service: Service) -> FileResponse:
    """json (description with weights: what the robot client loads), pytorch, c-source, c-header."""
    path, media = service.model_artifact(model_id, fmt)
    return FileResponse(path, media_type=media, filename=path.name)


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
    api = APIRouter(prefix="/api/v1", dependencies=[Depends(authorize)])
    api.include_router(jobs)
    api.include_router(datasets)
    api.include_router(trainings)
    api.include_router(models)
    api.include_router(tuning_router)

    @api.get("/health", tags=["meta"])
    def health() -> dict[str, str]:
        return {"status": "ok", "version": workers.__version__}

    @api.get("/systems", tags=["meta"])
    def systems() -> list[dict[str, Any]]:
        """The registered systems with their states, inputs and MPC parameters."""
        return [get_system(name).metadata() for name in system_names()]

    app.include_router(api)

    # the dashboard: static files, no build step; it reads the same /api/v1 as every client
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    return app
