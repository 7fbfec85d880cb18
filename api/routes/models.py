"""Models: the versions trainings registered, their training curves and artifacts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter
from fastapi.responses import FileResponse

from api.errors import problems
from api.routes import Limit, Offset, Service
from api.schemas import ModelOut, Page
from services.job_store import as_utc
from services.model_store import load_model_description
from services.models import ModelRow
from services.service import SynthesisService

router = APIRouter(prefix="/models", tags=["models"])


def model_out(service: SynthesisService, row: ModelRow) -> ModelOut:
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


@router.get("", response_model=Page[ModelOut])
def list_models(service: Service, limit: Limit = 50, offset: Offset = 0) -> Page[ModelOut]:
    """Model versions, newest first."""
    rows, total = service.trainings.list_models(limit, offset)
    return Page(items=[model_out(service, m) for m in rows], total=total, limit=limit, offset=offset)


@router.get("/{model_id}", response_model=ModelOut, responses=problems(404))
def get_model(model_id: str, service: Service) -> ModelOut:
    """A model's metrics, closed-loop validation, θ names and nominal values, normalisation."""
    return model_out(service, service.trainings.get_model(model_id))


@router.get("/{model_id}/history", responses=problems(404))
def get_model_history(model_id: str, service: Service) -> list[dict[str, Any]]:
    """Training curves: one record per epoch and network (network, epoch, train_loss, val_loss)."""
    return service.model_history(model_id)


@router.get("/{model_id}/artifacts/{fmt}", response_class=FileResponse, responses=problems(404))
def get_artifact(model_id: str, fmt: str, service: Service) -> FileResponse:
    """json (description with weights: what the robot client loads), pytorch, c-source, c-header."""
    path, media = service.model_artifact(model_id, fmt)
    return FileResponse(path, media_type=media, filename=path.name)
