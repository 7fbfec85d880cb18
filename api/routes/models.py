"""Models: the versions trainings registered, their training curves and artifacts."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from fastapi import APIRouter
from fastapi.responses import FileResponse

from api.errors import problems
from api.routes import Id, Limit, Offset, Service
from api.schemas import EpochRecord, ModelOut, Page
from services.model_store import load_model_description
from services.models import ModelRow
from services.service import SynthesisService

router = APIRouter(prefix="/models", tags=["models"])

ArtifactFormat = Literal[tuple(SynthesisService.ARTIFACTS)]  # type: ignore[valid-type]
"""The formats a model is downloadable in (the keys of SynthesisService.ARTIFACTS)."""


def model_out(service: SynthesisService, row: ModelRow) -> ModelOut:
    desc = load_model_description(Path(row.path))
    return ModelOut.of(
        row,
        **{name: desc[name] for name in ("parameter_names", "theta_nominal", "normalisation", "provenance")},
        artifacts={fmt: f"/api/v1/models/{row.id}/artifacts/{fmt}" for fmt in service.ARTIFACTS},
    )


@router.get("", response_model=Page[ModelOut])
def list_models(service: Service, limit: Limit = 50, offset: Offset = 0) -> Page[ModelOut]:
    """Model versions, newest first."""
    rows, total = service.trainings.list_models(limit, offset)
    return Page(items=[model_out(service, m) for m in rows], total=total, limit=limit, offset=offset)


@router.get("/{model_id}", response_model=ModelOut, responses=problems(404))
def get_model(model_id: Id, service: Service) -> ModelOut:
    """A model's metrics, closed-loop validation, θ names and nominal values, normalisation."""
    return model_out(service, service.trainings.get_model(model_id))


@router.get("/{model_id}/history", response_model=list[EpochRecord], responses=problems(404))
def get_model_history(model_id: Id, service: Service) -> list[EpochRecord]:
    """Training curves: one record per epoch and network."""
    return [EpochRecord.model_validate(record) for record in service.model_history(model_id)]


@router.get(
    "/{model_id}/artifacts/{fmt}",
    response_class=FileResponse,
    responses={
        200: {
            "content": {
                # the json artifact is the model card itself; the others are files
                media: {
                    "schema": {"type": "object"}
                    if media == "application/json"
                    else {"type": "string", "format": "binary"}
                }
                for _, media in SynthesisService.ARTIFACTS.values()
            }
        },
        **problems(404),
    },
)
def get_model_artifact(model_id: Id, fmt: ArtifactFormat, service: Service) -> FileResponse:
    """json (description with weights: what the robot client loads), pytorch, c-source, c-header."""
    path, media = service.model_artifact(model_id, fmt)
    return FileResponse(path, media_type=media, filename=path.name)
