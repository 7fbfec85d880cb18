"""Studies: the ask/tell endpoints robots use, and the study's state for people."""

from __future__ import annotations

import csv
import io
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.responses import PlainTextResponse
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from services.job_store import as_utc
from services.tuning import TuningEngine, study_defaults
from workers.systems import get_system, system_names

router = APIRouter(prefix="/studies", tags=["studies"])


def engine(request: Request) -> TuningEngine:
    return request.app.state.service.tuning


Engine = Annotated[TuningEngine, Depends(engine)]


class ParameterIn(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    name: str
    lower: float
    upper: float
    initial: float | None = None


class StudyCreate(BaseModel):
    """A tuning study; parameters default to every MPC parameter within the paper's bounds."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    system: str = Field("cartpole", description="registered system name")
    model_id: str | None = Field(None, description="the model whose θ is tuned (informational)")
    parameters: list[ParameterIn] | None = Field(None, min_length=1, max_length=64)
    strategy: Literal["turbo", "sobol"] = "turbo"
    seed: int = Field(0, ge=0, lt=2**31)
    length_init: float | None = Field(
        None,
        gt=0,
        le=1.6,
        description="TuRBO's initial base length; default: the paper's for the system (cartpole 0.4)",
    )
    success_tolerance: int = Field(3, ge=1, le=100)
    failure_tolerance: int | None = Field(
        None, ge=1, le=100, description="default: the paper's for the system (wheelbot 3), else ceil(max(4, d))"
    )
    noise_max: float = Field(0.1, gt=0, le=10)
    failure_reward: float | None = Field(
        None, description="reward recorded for a crashed episode; default: the system's (cartpole 0, wheelbot −1)"
    )
    lease_s: float = Field(600.0, gt=0, le=86_400, description="a pending trial is abandoned after this")
    grace_s: float = Field(300.0, ge=0, le=86_400, description="an abandoned trial still accepts a tell this long")

    @field_validator("system")
    @classmethod
    def _known_system(cls, value: str) -> str:
        if value not in system_names():
            raise ValueError(f"unknown system {value!r}; known systems: {', '.join(system_names())}")
        return value

    def store_spec(self) -> dict[str, Any]:
        defaults = study_defaults(self.system)
        spec = self.model_dump(exclude={"length_init", "success_tolerance", "failure_tolerance", "noise_max"})
        if spec["failure_reward"] is None:
            spec["failure_reward"] = defaults.failure_reward
        spec["parameters"] = None if self.parameters is None else [p.model_dump() for p in self.parameters]
        spec["settings"] = {
            "length_init": self.length_init if self.length_init is not None else defaults.length_init,
            "success_tolerance": self.success_tolerance,
            "failure_tolerance": self.failure_tolerance
            if self.failure_tolerance is not None
            else defaults.failure_tolerance,
            "noise_max": self.noise_max,
        }
        return spec


class AskIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    client_id: str = Field(min_length=1, max_length=200)


class TellIn(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    reward: float | None = Field(None, description="the episode's reward (finite)")
    failed: bool = Field(False, description="the episode crashed; recorded with the study's failure reward")
    reason: str | None = Field(None, max_length=2000)
    request_id: str | None = Field(None, max_length=200, description="a repeat with the same id is a no-op")

    @model_validator(mode="after")
    def _one_of(self) -> TellIn:
        if self.failed == (self.reward is not None):
            raise ValueError("give either a finite reward or failed: true")
        return self


def trial_out(t) -> dict[str, Any]:
    return {
        "trial_id": t.number,
        "theta": t.theta,
        "status": t.status,
        "reward": t.reward,
        "failure_reason": t.failure_reason,
        "client_id": t.client_id,
        "created_at": as_utc(t.created_at),
        "finished_at": t.finished_at and as_utc(t.finished_at),
    }


def _best(trials) -> Any:
    told = [t for t in trials if t.status in ("completed", "failed")]
    return max(told, key=lambda t: t.reward, default=None)


def study_summary(eng: TuningEngine, study) -> dict[str, Any]:
    trials = eng.trials(study.id)
    best = _best(trials)
    return {
        "id": study.id,
        "system": study.system,
        "model_id": study.model_id,
        "strategy": study.strategy,
        "state": study.state,
        "created_at": as_utc(study.created_at),
        "trials": len(trials),
        "told": sum(t.status in ("completed", "failed") for t in trials),
        "failed": sum(t.status == "failed" for t in trials),
        "best_reward": None if best is None else best.reward,
    }


def study_out(eng: TuningEngine, study) -> dict[str, Any]:
    trials = eng.trials(study.id)
    best = _best(trials)
    system = get_system(study.system)
    return {
        "id": study.id,
        "system": study.system,
        "model_id": study.model_id,
        "strategy": study.strategy,
        "seed": study.seed,
        "state": study.state,
        "parameters": study.parameters,
        "settings": study.settings,
        "failure_reward": study.failure_reward,
        "nominal": {p.name: p.nominal for p in system.parameters},
        "trust_region": study.turbo_state,
        "best": None if best is None else {"trial_id": best.number, "theta": best.theta, "reward": best.reward},
        "trials": [trial_out(t) for t in trials],
    }


@router.post("", status_code=201)
def create_study(
    body: StudyCreate,
    eng: Engine,
    response: Response,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> dict[str, Any]:
    study, created = eng.create_study(body.store_spec(), idempotency_key)
    if not created:
        response.status_code = 200
    return study_out(eng, study)


@router.get("")
def list_studies(
    eng: Engine, limit: Annotated[int, Query(ge=1, le=500)] = 50, offset: Annotated[int, Query(ge=0)] = 0
) -> dict[str, Any]:
    """Studies, newest first, with their trial counts and best reward."""
    rows, total = eng.list_studies(limit, offset)
    return {"items": [study_summary(eng, r) for r in rows], "total": total, "limit": limit, "offset": offset}


@router.get("/{study_id}")
def get_study(study_id: str, eng: Engine) -> dict[str, Any]:
    return study_out(eng, eng.get_study(study_id))


@router.post("/{study_id}/ask")
def ask(study_id: str, body: AskIn, eng: Engine) -> dict[str, Any]:
    """θ for the robot's next episode: the same pending trial again if this client has one."""
    t = eng.ask(study_id, body.client_id)
    return {"trial_id": t.number, "theta": t.theta}


@router.post("/{study_id}/trials/{trial_id}/tell")
def tell(study_id: str, trial_id: int, body: TellIn, eng: Engine) -> dict[str, Any]:
    t = eng.tell(study_id, trial_id, body.reward, body.failed, body.reason, body.request_id)
    return trial_out(t)


@router.post("/{study_id}/close")
def close(study_id: str, eng: Engine) -> dict[str, Any]:
    return study_out(eng, eng.close_study(study_id))


@router.get("/{study_id}/trials.csv", response_class=PlainTextResponse)
def trials_csv(study_id: str, eng: Engine) -> str:
    study = eng.get_study(study_id)
    names = [p["name"] for p in study.parameters]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["trial_id", "status", "reward", "client_id", *names, "failure_reason"])
    for t in eng.trials(study_id):
        w.writerow([t.number, t.status, t.reward, t.client_id, *(t.theta[n] for n in names), t.failure_reason or ""])
    return buf.getvalue()
