"""The contract of trainings and models: POST /trainings, a training, a model version."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
)

from api.schemas.common import (
    ID_PATTERN,
    FromRow,
    Strict,
    UtcDatetime,
)
from services.models import RunState
from workers.training import TrainingSettings


class EpochRecord(BaseModel):
    """One epoch of one network's training."""

    network: Literal["action", "sensitivity"] = Field(description="Ũ (action) or G̃ (sensitivity)")
    epoch: int
    train_loss: float
    val_loss: float


class TrainingCreate(TrainingSettings, Strict):
    """A training run on a dataset (the dataset of a synthesis job, by its id): the settings of
    the training (:class:`workers.training.TrainingSettings`), which dataset, and whether to follow it."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    dataset_id: str = Field(pattern=ID_PATTERN, description="id of the dataset (= its synthesis job)")
    follow: bool = Field(
        False, description="on a running job: retrain as new shards commit, one model version per round"
    )
    also_dataset_ids: list[Annotated[str, Field(pattern=ID_PATTERN)]] = Field(
        default_factory=list,
        max_length=64,
        description="more datasets of the same system to train on together with dataset_id (each with a finished "
        "shard), as paampc train --dataset repeated",
    )
    init_model_id: str | None = Field(
        None,
        pattern=ID_PATTERN,
        description="a model of the same system, structure and networks to start from (a warm start: its weights "
        "and normalisation), as paampc train --init-model; None: from scratch",
    )

    def settings(self) -> TrainingSettings:
        """The training's settings, without the dataset and follow."""
        return TrainingSettings.from_record(self.model_dump())


class TrainingProgress(EpochRecord):
    """The last epoch a running training reported."""

    n_samples: int = Field(description="ok rows it trains and validates on")


class TrainingOut(FromRow):
    """A training: its state, the model version it made, the options it runs with."""

    id: str
    dataset_id: str
    state: RunState
    attempts: int
    error: str | None = Field(description="why the training failed")
    model_id: str | None = Field(description="the newest model version it made")
    rounds: int = Field(description="finished training rounds (more than one when following a running job)")
    shards_used: int = Field(description="committed shards the newest model was trained on")
    options: dict[str, Any] = Field(
        description="the request's fields with every network default filled (TrainingCreate's names): what is trained"
    )
    cancel_requested: bool
    created_at: UtcDatetime
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
    progress: TrainingProgress | None = Field(description="the last epoch record; None before the first")


class ProvenanceOut(BaseModel):
    """Where a model came from (the model card's provenance)."""

    datasets: list[str] = Field(description="the dataset directories trained on")
    dataset_rows: int = Field(description="rows of their committed shards, failed samples included")
    ok_rows: int = Field(description="rows trained and held out on (status ok)")
    seed: int
    code_version: str | None = Field(description="paampc version that synthesised the data")
    git_commit: str | None = Field(description="commit of the code that trained; None outside a git checkout")
    init_model: str | None = Field(
        None, description="the model.json whose weights and normalisation the training started from; None: from scratch"
    )


class ModelOut(FromRow):
    """A model version: what it was trained on, how good it is, what a robot needs to run it."""

    id: str
    shipped: bool = Field(description="shipped with paampc (read-only, under models/), not trained by this service")
    training_id: str | None = Field(description="the training that made it; None for a shipped model")
    dataset_id: str | None = Field(description="the dataset it was trained on; None for a shipped model")
    system: str
    created_at: UtcDatetime
    metrics: dict[str, Any] = Field(
        description="held-out errors of Ũ and G̃ (rmse_u, rmse_g per parameter, relative ones), sizes, times"
    )
    validation: dict[str, Any] | None = Field(
        description="closed-loop validation: episodes, success rate and rewards per scenario (the system's task)"
    )
    parameter_names: list[str]
    theta_nominal: list[float]
    normalisation: dict[str, list[float]] = Field(description="means and scales of the networks' inputs and outputs")
    provenance: ProvenanceOut
    artifacts: dict[str, str] = Field(description="format → API path of the file (GET /models/{id}/artifacts/{fmt})")
