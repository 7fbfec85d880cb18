"""The contract of campaigns: POST /campaigns, a campaign with its rounds."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import ConfigDict, Field, field_validator

from api.schemas.common import FromRow, Strict, SystemName, UtcDatetime, registered_system
from workers.campaign import CampaignSpec
from workers.systems import CampaignBudget, CampaignRecipe, CampaignTargets

CampaignState = Literal["queued", "running", "succeeded", "stopped", "failed", "cancelled"]
CampaignStep = Literal["label", "train", "select", "test"]


class TargetsIn(CampaignTargets, Strict):
    """When the policy is worth tuning (:class:`workers.systems.CampaignTargets`)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class BudgetIn(CampaignBudget, Strict):
    """What the campaign may spend (:class:`workers.systems.CampaignBudget`)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class RecipeIn(CampaignRecipe, Strict):
    """How each round labels and trains (:class:`workers.systems.CampaignRecipe`)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class CampaignCreate(CampaignSpec, Strict):
    """A campaign: from a system plugin to a validated policy worth tuning, unattended."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    system: SystemName
    targets: TargetsIn | None = Field(None, description="when the policy is worth tuning; default: the system's")
    budget: BudgetIn = Field(default_factory=BudgetIn, description="what the campaign may spend")
    recipe: RecipeIn | None = Field(None, description="how each round labels and trains; default: the system's")

    @field_validator("system")
    @classmethod
    def _known_system(cls, value: str) -> str:
        return registered_system(value)

    def spec(self) -> CampaignSpec:
        return CampaignSpec.model_validate(self.model_dump())


class CampaignOut(FromRow):
    """A campaign: its spec with every default filled, where it is, what each round made and measured."""

    id: str
    system: str
    state: CampaignState
    round: int = Field(description="the round under way (the last one once finished)")
    step: CampaignStep = Field(description="the step of that round to do next")
    spec: dict[str, Any] = Field(description="seed, targets, budget and recipe (CampaignCreate's names), filled")
    rounds: list[dict[str, Any]] = Field(
        description="per round: the probe's figures and failed_plants, job_ids, kind, samples and "
        "samples_by_kind (label), training_ids and model_ids (train), the selection "
        "figures per model and the chosen model_id (select), the test figures (test), core_hours spent so far"
    )
    best_model_id: str | None = Field(description="the model of highest selection score so far (open a study on it)")
    core_hours: float = Field(description="core-hours spent: shards, trainings and evaluations")
    stop_reason: str | None = Field(description="why it ended: targets met, a budget, no improvement, cancelled")
    error: str | None = Field(description="why it failed")
    cancel_requested: bool
    created_at: UtcDatetime
    finished_at: UtcDatetime | None
