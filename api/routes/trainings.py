"""Trainings: queue one on a dataset, follow its progress, cancel it."""

from __future__ import annotations

from fastapi import APIRouter, Response

from api.errors import problems
from api.routes import Id, IdempotencyKey, Limit, Offset, Service, link, repeated
from api.schemas import Page, TrainingCreate, TrainingOut
from services.models import TrainingRow
from services.service import SynthesisService

router = APIRouter(prefix="/trainings", tags=["trainings"])


def training_out(service: SynthesisService, row: TrainingRow) -> TrainingOut:
    return TrainingOut.of(row, progress=service.trainings.progress(row))


@router.post(
    "",
    status_code=201,
    response_model=TrainingOut,
    responses={
        201: {
            "links": {
                **link("getTraining", training_id="$response.body#/id"),
                **link("cancelTraining", training_id="$response.body#/id"),
            }
        },
        **repeated(TrainingOut),
        **problems(404, 409),
    },
)
def create_training(
    body: TrainingCreate,
    service: Service,
    response: Response,
    idempotency_key: IdempotencyKey = None,
) -> TrainingOut:
    """Queue a training on a dataset with at least one finished shard (else 409). With an
    ``Idempotency-Key`` a repeat returns the first training (200)."""
    row, created = service.trainings.create(
        body.dataset_id,
        body.settings(),
        body.follow,
        service.models_root,
        idempotency_key,
        body.also_dataset_ids,
        body.init_model_id,
    )
    if not created:
        response.status_code = 200
    return training_out(service, row)


@router.get("", response_model=Page[TrainingOut])
def list_trainings(service: Service, limit: Limit = 50, offset: Offset = 0) -> Page[TrainingOut]:
    """Trainings, newest first."""
    rows, total = service.trainings.list(limit, offset)
    return Page(items=[training_out(service, r) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{training_id}", response_model=TrainingOut, responses=problems(404))
def get_training(training_id: Id, service: Service) -> TrainingOut:
    """A training with its last epoch record."""
    return training_out(service, service.trainings.get(training_id))


@router.post("/{training_id}/cancel", response_model=TrainingOut, responses=problems(404, 409))
def cancel_training(training_id: Id, service: Service) -> TrainingOut:
    """Cancel a queued or running training; a finished one gives 409."""
    return training_out(service, service.trainings.request_cancel(training_id))
