"""Synthesis jobs: submit, list, inspect, cancel."""

from __future__ import annotations

from fastapi import APIRouter, Response

from api.errors import problems
from api.routes import Id, IdempotencyKey, Limit, Offset, Service, link, repeated
from api.schemas import JobCreate, JobOut, Page
from services.job_store import as_utc
from services.models import JobRow, RunState
from services.service import SynthesisService

router = APIRouter(prefix="/jobs", tags=["jobs"])


def job_out(service: SynthesisService, job: JobRow, with_shards: bool = False) -> JobOut:
    shards = service.jobs.shards(job.id)
    progress = service.jobs.progress(job, shards)
    return JobOut(
        id=job.id,
        state=RunState(job.state),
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


@router.post(
    "",
    status_code=201,
    response_model=JobOut,
    responses={
        201: {
            "links": {**link("getJob", job_id="$response.body#/id"), **link("cancelJob", job_id="$response.body#/id")}
        },
        **repeated(JobOut),
        **problems(404, 409),
    },
)
def create_job(
    body: JobCreate,
    service: Service,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> JobOut:
    """Queue a synthesis job. With an ``Idempotency-Key`` a repeat returns the first job (200), the
    key with another body 409; an unknown policy_model_id 404."""
    spec = body.to_spec(service.policy_model_path(body.policy_model_id, body.system))
    job, created = service.jobs.create_job(spec, str(service.store_root), idempotency_key, body.priority)
    if not created:
        response.status_code = 200
    response.headers["Location"] = f"/api/v1/jobs/{job.id}"
    return job_out(service, job)


@router.get("", response_model=Page[JobOut])
def list_jobs(service: Service, state: RunState | None = None, limit: Limit = 50, offset: Offset = 0) -> Page[JobOut]:
    """Jobs, newest first, optionally only those in one state."""
    rows, total = service.jobs.list_jobs(state, limit, offset)
    return Page(items=[job_out(service, j) for j in rows], total=total, limit=limit, offset=offset)


@router.get("/{job_id}", response_model=JobOut, responses=problems(404))
def get_job(job_id: Id, service: Service) -> JobOut:
    """A job with its shards and progress."""
    return job_out(service, service.jobs.get_job(job_id), with_shards=True)


@router.post("/{job_id}/cancel", response_model=JobOut, responses=problems(404, 409))
def cancel_job(job_id: Id, service: Service) -> JobOut:
    """Cancel a queued or running job; running shards stop between samples, committed
    shards stay readable. A finished job gives 409."""
    return job_out(service, service.cancel_job(job_id), with_shards=True)
