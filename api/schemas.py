"""The client–server contract: request and response bodies of the REST API (pydantic v2)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from services.training import TrainingSettings
from workers.job import JobSpec
from workers.systems import get_system, system_names

JobStateName = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def registered_system(name: str) -> str:
    """``name`` if a system of that name is registered, else a validation error listing them."""
    if name not in system_names():
        raise ValueError(f"unknown system {name!r}; known systems: {', '.join(system_names())}")
    return name


class Region(Strict):
    """Box of initial states, one entry per state of the system, in its units."""

    lower: list[float] = Field(description="lower corner")
    upper: list[float] = Field(description="upper corner, strictly above lower")

    @model_validator(mode="after")
    def _ordered(self) -> Region:
        if len(self.lower) != len(self.upper):
            raise ValueError("lower and upper need the same number of values")
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True)):
            if not lo < hi:
                raise ValueError(f"entry {i}: lower {lo} must be below upper {hi}")
        return self


class SolverOptions(Strict):
    """Overrides of the system's OCP solver settings; unknown names are rejected."""

    starts: int | None = Field(None, ge=1, le=32, description="maximum starts of the multi-start")
    max_iter: int | None = Field(None, ge=5, le=5000, description="IPOPT iterations per start")
    ipopt_tol: float | None = Field(None, ge=1e-14, le=1e-6, description="IPOPT tol")

    def overrides(self) -> dict[str, float]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class JobCreate(Strict):
    """A synthesis job."""

    system: str = Field(description="registered system name", examples=["cartpole"])
    samples: int = Field(gt=0, le=50_000_000, description="number of sampled states (rows)")
    shard_size: int = Field(JobSpec.shard_size, gt=0, le=100_000, description="samples per shard")
    seed: int = Field(JobSpec.seed, ge=0, lt=2**31, description="seed of the whole job")
    region: Region | None = Field(None, description="sampling box; default: the system's")
    check_fraction: float = Field(
        JobSpec.check_fraction, ge=0.0, le=1.0, description="share of samples checked by finite differences"
    )
    sampling: Literal["uniform", "closed_loop", "policy"] = Field(
        JobSpec.sampling,
        description="uniform in the region, along noisy closed-loop runs of the MPC, or of a trained model (DAgger)",
    )
    rollout_steps: int = Field(
        JobSpec.rollout_steps, ge=1, le=100_000, description="closed_loop, policy: control steps per run"
    )
    policy_model_id: str | None = Field(
        None, max_length=64, description="policy: the model whose π(s, θ_nom) drives the runs"
    )
    priority: int = Field(
        0, ge=-100, le=100, description="higher runs first; equal priorities are first come first served"
    )
    options: SolverOptions = Field(default_factory=SolverOptions)

    @field_validator("system")
    @classmethod
    def _known_system(cls, value: str) -> str:
        return registered_system(value)

    @model_validator(mode="after")
    def _region_fits(self) -> JobCreate:
        if self.region is not None:
            names = get_system(self.system).state_names
            if len(self.region.lower) != len(names):
                raise ValueError(f"region needs {len(names)} values per corner ({', '.join(names)})")
        return self

    def to_spec(self, policy_model: str | None = None) -> JobSpec:
        """The job this request describes; ``policy_model``: the directory of the model named by
        ``policy_model_id``, resolved by the service."""
        fields = self.model_dump(exclude={"priority", "policy_model_id", "options"})
        return JobSpec.from_json({**fields, "options": self.options.overrides(), "policy_model": policy_model})

    @model_validator(mode="after")
    def _policy_model_with_policy_sampling(self) -> JobCreate:
        if (self.sampling == "policy") != (self.policy_model_id is not None):
            raise ValueError("policy_model_id is given exactly when sampling is policy")
        return self


class JobProgressOut(BaseModel):
    samples_total: int
    samples_done: int
    accepted: int
    failed: int
    shards_total: int
    shards_done: int
    shards_running: int
    shards_failed: int
    rate: float = Field(description="samples per second since the job started")
    eta_s: float | None = Field(description="seconds to completion at that rate")


class ShardOut(BaseModel):
    index: int
    state: str
    attempts: int
    n_samples: int
    n_rows: int
    accepted: int
    last_error: str | None
    node_id: str | None
    status_counts: dict[str, int]


class JobOut(BaseModel):
    id: str
    state: JobStateName
    system: str
    samples: int
    shard_size: int
    seed: int
    check_fraction: float
    sampling: str
    rollout_steps: int
    policy_model: str | None = Field(description="policy sampling: directory of the driving model")
    priority: int
    region: dict[str, list[float]] | None
    options: dict[str, float]
    error: str | None
    cancel_requested: bool
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    dataset_id: str
    progress: JobProgressOut
    shards: list[ShardOut] | None = None


Item = TypeVar("Item", bound=BaseModel)


class Page(BaseModel, Generic[Item]):
    """One page of a list, newest first: every list endpoint answers with this envelope."""

    items: list[Item]
    total: int = Field(description="items in the whole list")
    limit: int
    offset: int


class DatasetShardOut(BaseModel):
    index: int
    file: str
    uri: str
    download: str
    rows: int
    size_bytes: int


class DatasetOut(BaseModel):
    id: str
    job_state: str
    rows: int
    status_counts: dict[str, int]
    shards: list[DatasetShardOut]
    arrow_schema: list[dict[str, str]]
    metadata: dict[str, Any]


class FieldError(BaseModel):
    """One invalid input: where it is and why it was refused."""

    field: str = Field(
        description="dotted name of the input (body fields bare, others prefixed: 'query.limit', 'path.job_id'); "
        "empty where the body as a whole was refused",
        examples=["samples"],
    )
    reason: str = Field(description="why, in words a user can act on", examples=["Input should be greater than 0"])


class Problem(BaseModel):
    """Every error body (RFC 9457 problem details, media type application/problem+json)."""

    type: str = Field(
        description="URI naming the kind of problem: urn:paampc:problem:<kind>, or about:blank for a plain HTTP "
        "status (an unknown path, a method a path does not allow)",
        examples=["urn:paampc:problem:invalid-input"],
    )
    title: str = Field(description="short summary of the kind, the same for every problem of a type")
    status: int = Field(ge=400, le=599, description="the HTTP status code")
    detail: str = Field(description="what went wrong with this request")
    errors: list[FieldError] = Field(
        default_factory=list, description="invalid input (422): one entry per refused field; empty otherwise"
    )


class TrainingCreate(Strict):
    """A training run on a dataset (the dataset of a synthesis job, by its id)."""

    dataset_id: str = Field(description="id of the dataset (= its synthesis job)")
    seed: int = Field(TrainingSettings.seed, ge=0, lt=2**31)
    epochs: int = Field(
        TrainingSettings.epochs, ge=1, le=100_000, description="upper bound per network (early stopping)"
    )
    batch_size: int = Field(TrainingSettings.batch_size, ge=1, le=1_000_000)
    patience: int = Field(TrainingSettings.patience, ge=1, le=10_000)
    loss: Literal["l1.5", "mse"] = TrainingSettings.loss
    activation: Literal["tanh", "relu", "gelu", "relu-tanh"] | None = Field(
        None, description="None: the system's (GET /systems)"
    )
    action_hidden: list[int] | None = Field(
        None, min_length=1, max_length=32, description="widths of Ũ's hidden layers; None: the system's"
    )
    sensitivity_hidden: list[int] | None = Field(
        None, min_length=1, max_length=32, description="widths of G̃'s hidden layers; None: the system's"
    )
    action_lr: float | None = Field(None, gt=0, lt=1, description="None: the system's")
    linear_skip: bool | None = Field(
        None, description="a linear map of the state added to both networks' outputs; None: the system's"
    )
    sensitivity_lr: float | None = Field(None, gt=0, lt=1, description="None: the system's")
    structure: Literal["system", "ampc"] = Field(
        "system",
        description="around the networks: the system's own controller (wheelbot: its deployed LQR plus the networks' "
        "residual clipped to 0.1 N m, every 6 ms) or the plain AMPC at the OCP's dt",
    )
    validation_instances: int = Field(20, ge=0, le=1000, description="random plant instances, (b) and (c)")
    validation_states: int = Field(10, ge=0, le=1000, description="random initial states on the nominal plant")
    follow: bool = Field(
        False, description="on a running job: retrain as new shards commit, one model version per round"
    )

    @field_validator("action_hidden", "sensitivity_hidden")
    @classmethod
    def _positive(cls, widths: list[int] | None) -> list[int] | None:
        if widths is not None and any(w <= 0 or w > 4096 for w in widths):
            raise ValueError("layer widths must lie in 1..4096")
        return widths


class TrainingOut(BaseModel):
    id: str
    dataset_id: str
    state: str
    attempts: int
    error: str | None
    model_id: str | None
    rounds: int
    shards_used: int
    options: dict[str, Any]
    cancel_requested: bool
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    progress: dict[str, Any] | None = Field(description="last epoch record: network, epoch, train/val loss")


class ModelOut(BaseModel):
    id: str
    training_id: str
    dataset_id: str
    system: str
    created_at: datetime
    metrics: dict[str, Any]
    validation: dict[str, Any] | None
    parameter_names: list[str]
    theta_nominal: list[float]
    normalisation: dict[str, list[float]]
    provenance: dict[str, Any]
    artifacts: dict[str, str]


# -- studies ------------------------------------------------------------------------------

StudyStateName = Literal["open", "closed"]
TrialStatusName = Literal["pending", "completed", "failed", "abandoned"]


class StudyParameter(Strict):
    """One tuned parameter of a study: its search range and where the search starts."""

    model_config = ConfigDict(allow_inf_nan=False)
    name: str = Field(description="an MPC parameter of the system")
    lower: float
    upper: float
    initial: float | None = Field(None, description="first trial's value; default θ_nom (always set in a response)")


class StudyCreate(Strict):
    """A tuning study; parameters default to every MPC parameter within the paper's bounds."""

    model_config = ConfigDict(allow_inf_nan=False)
    system: str = Field(description="registered system name", examples=["cartpole"])
    model_id: str | None = Field(None, description="the model whose θ is tuned (informational)")
    parameters: list[StudyParameter] | None = Field(None, min_length=1, max_length=64)
    strategy: Literal["turbo", "sobol"] = "turbo"
    seed: int = Field(0, ge=0, lt=2**31)
    length_init: float | None = Field(
        None,
        gt=0,
        le=1.6,
        description="TuRBO's initial base length; default: the system's",
    )
    success_tolerance: int = Field(3, ge=1, le=100)
    failure_tolerance: int | None = Field(
        None, ge=1, le=100, description="non-improvements that halve L; default: the system's, else ceil(max(4, d))"
    )
    noise_max: float = Field(0.1, gt=0, le=10)
    failure_reward: float | None = Field(
        None, description="reward recorded for a crashed episode; default: the system's"
    )
    lease_s: float = Field(600.0, gt=0, le=86_400, description="a pending trial is abandoned after this")
    grace_s: float = Field(300.0, ge=0, le=86_400, description="an abandoned trial still accepts a tell this long")

    @field_validator("system")
    @classmethod
    def _known_system(cls, value: str) -> str:
        return registered_system(value)

    def store_spec(self) -> dict[str, Any]:
        defaults = get_system(self.system).study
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


class AskIn(Strict):
    client_id: str = Field(min_length=1, max_length=200, description="the robot asking; one pending trial each")


class TellIn(Strict):
    """An episode's outcome: a finite ``reward``, or ``failed: true`` with a reason."""

    model_config = ConfigDict(allow_inf_nan=False)
    reward: float | None = Field(None, description="the episode's reward (finite)")
    failed: bool = Field(False, description="the episode crashed; recorded with the study's failure reward")
    reason: str | None = Field(None, max_length=2000)
    request_id: str | None = Field(None, max_length=200, description="a repeat with the same id is a no-op")

    @model_validator(mode="after")
    def _one_of(self) -> TellIn:
        if self.failed == (self.reward is not None):
            raise ValueError("give either a finite reward or failed: true")
        return self


class AskOut(BaseModel):
    """The θ for the robot's next episode."""

    trial_id: int
    theta: dict[str, float] = Field(description="parameter name → value")


class TrialOut(AskOut):
    status: TrialStatusName
    reward: float | None = Field(description="the measured reward, or the study's failure reward for a crash")
    failure_reason: str | None
    client_id: str
    created_at: datetime
    finished_at: datetime | None


class BestOut(AskOut):
    """The told trial with the highest reward."""

    reward: float


class StudySettings(BaseModel):
    """The TuRBO settings a study runs with (the request's, else the system's defaults)."""

    length_init: float
    success_tolerance: int
    failure_tolerance: int | None = Field(description="None: ceil(max(4, d))")
    noise_max: float


class TrustRegionOut(BaseModel):
    """TuRBO's trust region after the told trials, in the unit cube of the parameters' bounds."""

    dim: int
    length: float = Field(description="side length L")
    success_counter: int
    failure_counter: int
    best_value: float | None = Field(description="best reward so far; None before the first tell")
    collapsed: bool
    restarts: int
    history: list[float] = Field(description="L after each told trial")


class StudySummaryOut(BaseModel):
    """A study in a list: its trial counts and best reward."""

    id: str
    system: str
    model_id: str | None
    strategy: str
    state: StudyStateName
    created_at: datetime
    trials: int
    told: int
    failed: int
    best_reward: float | None


class StudyOut(BaseModel):
    """A study with every trial, the best one and the trust region."""

    id: str
    system: str
    model_id: str | None
    strategy: str
    seed: int
    state: StudyStateName
    created_at: datetime
    parameters: list[StudyParameter]
    settings: StudySettings
    failure_reward: float
    nominal: dict[str, float] = Field(description="θ_nom of every MPC parameter of the system")
    trust_region: TrustRegionOut | None
    best: BestOut | None
    trials: list[TrialOut]
