"""Synthesis jobs: submit, list, inspect (with an ETag), page through shards, cancel."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from api.errors import problems
from api.routes import Id, IdempotencyKey, Limit, Offset, Service, conditional, link, not_modified, repeated
from api.schemas import JobCreate, JobOut, JobProgressOut, Page, ShardOut
from services.job_store import JobProgress
from services.models import JobRow, RunState
from services.service import SynthesisService

router = APIRouter(prefix="/jobs", tags=["jobs"])


def job_out(job: JobRow, progress: JobProgress, status_counts: dict[str, int] | None = None) -> JobOut:
    return JobOut.of(job, dataset_id=job.id, progress=JobProgressOut.of(progress, status_counts=status_counts))


def job_detail(service: SynthesisService, job: JobRow) -> JobOut:
    """A job with its progress and sample status counts: two aggregates, no shard row loaded."""
    return job_out(job, service.jobs.progress(job), service.jobs.status_counts(job.id))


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
    spec.validate()  # what only the system can tell (e.g. a solver option it does not support): 422 before queueing
    job, created = service.jobs.create_job(spec, str(service.store_root), idempotency_key, body.priority)
    if not created:
        response.status_code = 200
    response.headers["Location"] = f"/api/v1/jobs/{job.id}"
    return job_detail(service, job)


@router.get("", response_model=Page[JobOut])
def list_jobs(service: Service, state: RunState | None = None, limit: Limit = 50, offset: Offset = 0) -> Page[JobOut]:
    """Jobs, newest first, optionally only those in one state; their progress comes from one
    aggregate over the listed jobs' shards."""
    rows, total = service.jobs.list_jobs(state, limit, offset)
    progress = service.jobs.progress_of(rows)
    return Page(items=[job_out(j, progress[j.id]) for j in rows], total=total, limit=limit, offset=offset)


@router.get(
    "/{job_id}",
    response_model=JobOut,
    responses={
        200: {"links": link("listJobShards", job_id="$request.path.job_id")},
        **not_modified(),
        **problems(404),
    },
)
def get_job(job_id: Id, service: Service, request: Request) -> Response:
    """A job with its progress and sample status counts (its shards: GET /jobs/{id}/shards). The
    answer carries an ``ETag``; with ``If-None-Match`` naming it, an unchanged job answers 304."""
    return conditional(request, job_detail(service, service.jobs.get_job(job_id)))


@router.get("/{job_id}/shards", response_model=Page[ShardOut], responses=problems(404))
def list_job_shards(job_id: Id, service: Service, limit: Limit = 100, offset: Offset = 0) -> Page[ShardOut]:
    """One page of a job's shards in index order: their attempts, rows and last errors."""
    rows, total = service.jobs.shard_page(job_id, limit, offset)
    return Page(items=[ShardOut.of(sh) for sh in rows], total=total, limit=limit, offset=offset)


@router.post("/{job_id}/cancel", response_model=JobOut, responses=problems(404, 409))
def cancel_job(job_id: Id, service: Service) -> JobOut:
    """Cancel a queued or running job; running shards stop between samples, committed
    shards stay readable. A finished job gives 409."""
    return job_detail(service, service.cancel_job(job_id))
