"""The client–server contract: request and response bodies of the REST API (pydantic v2)."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Generic, Literal, Self, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    ValidationInfo,
    field_validator,
    model_validator,
)

from services.job_store import as_utc
from services.models import RunState
from workers.job import JobSpec, Sampling
from workers.settings import INT32_MAX, Bounded, JsonInt, plain_descriptions
from workers.systems import SolverOverrides, get_system, system_names
from workers.training import TrainingSettings
from workers.turbo import TurboOptions, TurboSettings

INT64_MAX = 2**63 - 1
"""Largest OFFSET SQLite and PostgreSQL take."""
MAX_SHARDS = 10_000
"""Shards one job may have: each is a row written when the job is queued."""
ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
"""What every id of this API looks like (hex for created records, a directory name for a shipped model)."""


class Strict(BaseModel):
    """A request body: unknown fields and coerced types (false for 0, "1" for 1) are refused, so
    that what the schema says is what is accepted."""

    model_config = ConfigDict(extra="forbid", strict=True)


def registered_system(name: str) -> str:
    """``name`` if a system of that name is registered, else a validation error listing them."""
    if name not in system_names():
        raise ValueError(f"unknown system {name!r}; known systems: {', '.join(system_names())}")
    return name


def _system_enum(schema: dict[str, Any]) -> None:
    # the registered systems, read when the schema is built: a plugin installed later appears
    # in the document of the next start, and a client can offer the names as a choice
    schema["enum"] = system_names()


SystemName = Annotated[
    str, Field(description="a registered system (GET /systems)", examples=["cartpole"], json_schema_extra=_system_enum)
]
Strategy = Literal["turbo", "sobol"]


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


class SolverOptions(SolverOverrides, Strict):  # type: ignore[misc,valid-type]
    """Overrides of the system's OCP solver settings (:class:`workers.systems.OcpSettings`); unknown
    names are rejected."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


def _job_schema(schema: dict[str, Any]) -> None:
    plain_descriptions(schema)
    # what _policy_model_with_policy_sampling checks, said in JSON Schema for clients and fuzzers
    schema.update(
        {
            "if": {"properties": {"sampling": {"const": "policy"}}, "required": ["sampling"]},
            "then": {"required": ["policy_model_id"], "properties": {"policy_model_id": {"type": "string"}}},
            "else": {
                "if": {"properties": {"sampling": {"const": "task"}}, "required": ["sampling"]},
                "then": {},
                "else": {"properties": {"policy_model_id": {"type": "null"}}},
            },
        }
    )


class JobCreate(Sampling, Strict):
    """A synthesis job: the system, its sampling (:class:`workers.job.Sampling`), where from, how solved."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, json_schema_extra=_job_schema)

    system: SystemName
    region: Region | None = Field(
        None, description="sampling box, one value per state of the system per corner (else 422); default: the system's"
    )
    policy_model_id: str | None = Field(
        None,
        pattern=ID_PATTERN,
        description="required with sampling policy, optional with task, else absent (422): the model whose π(s, θ) "
        "drives the runs",
    )
    priority: JsonInt = Field(
        0, ge=-100, le=100, description="higher runs first; equal priorities are first come first served"
    )
    options: SolverOptions = Field(default_factory=SolverOptions)

    @field_validator("system")
    @classmethod
    def _known_system(cls, value: str) -> str:
        return registered_system(value)

    @model_validator(mode="after")
    def _region_fits(self) -> JobCreate:
        if math.ceil(self.samples / self.shard_size) > MAX_SHARDS:
            raise ValueError(f"samples / shard_size gives more than {MAX_SHARDS} shards")
        if self.region is not None:
            names = get_system(self.system).state_names
            if len(self.region.lower) != len(names):
                raise ValueError(f"region needs {len(names)} values per corner ({', '.join(names)})")
        return self

    def to_spec(self, policy_model: str | None = None) -> JobSpec:
        """The job this request describes; ``policy_model``: the directory of the model named by
        ``policy_model_id``, resolved by the service."""
        fields = self.model_dump(exclude={"priority", "policy_model_id", "options"})
        return JobSpec.from_json({**fields, "options": self.options.given(), "policy_model": policy_model})

    @model_validator(mode="after")
    def _policy_model_with_policy_sampling(self) -> JobCreate:
        if self.sampling == "policy" and self.policy_model_id is None:
            raise ValueError("policy_model_id is required with sampling policy")
        if self.sampling not in ("policy", "task") and self.policy_model_id is not None:
            raise ValueError("policy_model_id is given only with sampling policy or task")
        return self


UtcDatetime = Annotated[datetime, AfterValidator(as_utc)]
"""A timestamp of a row, in UTC (SQLite hands them back naive)."""


class FromRow(BaseModel):
    """A response filled from the attributes of a record (an ORM row, a row of a select, a
    dataclass) of the same names; :meth:`of` adds the fields the record does not hold."""

    model_config = ConfigDict(from_attributes=True)

    @classmethod
    def of(cls, record: object, **computed: object) -> Self:
        """The response of ``record``, with ``computed`` (field → value) over its attributes."""
        return cls.model_validate(_Overlay(record, computed) if computed else record)


class _Overlay:
    """``record``'s attributes with ``computed`` over them, as from_attributes reads them."""

    def __init__(self, record: object, computed: dict[str, object]) -> None:
        self._record, self._computed = record, computed

    def __getattr__(self, name: str) -> object:
        return self._computed[name] if name in self._computed else getattr(self._record, name)


class JobProgressOut(FromRow):
    """How far a job is, in samples and shards."""

    samples_total: int = Field(description="samples the job was asked for")
    samples_done: int = Field(description="samples of committed shards")
    accepted: int = Field(description="committed samples whose solve is ok")
    failed: int = Field(description="committed samples whose solve failed (rows with null tensors)")
    shards_total: int
    shards_done: int
    shards_running: int
    shards_failed: int
    rate: float = Field(description="samples per second from the job's start to its last committed shard")
    eta_s: float | None = Field(description="seconds to completion at that rate")
    status_counts: dict[str, int] | None = Field(
        None, description="committed rows per solve status (GET /jobs/{id} only; the list leaves it out)"
    )


SampleStatus = Literal["ok", "infeasible", "degenerate", "failed"]


class ShardOut(FromRow):
    """One shard of a job: its attempts and what it wrote."""

    index: int
    state: RunState
    attempts: int
    n_samples: int = Field(description="samples the shard computes")
    n_rows: int = Field(description="rows written (failed samples included)")
    accepted: int = Field(description="rows whose solve is ok")
    last_error: str | None
    node_id: str | None = Field(description="the Ray node that ran the last attempt")
    status_counts: dict[str, int] = Field(description="rows per solve status (ok, infeasible, degenerate, failed)")


class JobOut(Sampling, FromRow):
    """A synthesis job: what it computes (the request with every default filled) and how far it is."""

    model_config = ConfigDict(from_attributes=True, json_schema_serialization_defaults_required=True)
    id: str
    state: RunState
    system: str
    policy_model: str | None = Field(description="policy sampling: directory of the driving model")
    priority: int
    region: Region | None = Field(description="the sampling box; None: the system's")
    options: dict[str, bool | float] = Field(
        description="the solver overrides the job runs with (SolverOptions' names)"
    )
    error: str | None = Field(description="why the job failed")
    cancel_requested: bool
    created_at: UtcDatetime
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
    dataset_id: str = Field(description="the dataset the job writes (GET /datasets/{id})")
    progress: JobProgressOut


Item = TypeVar("Item", bound=BaseModel)


class Page(BaseModel, Generic[Item]):
    """One page of a list, newest first: every list endpoint answers with this envelope."""

    items: list[Item]
    total: int = Field(description="items in the whole list")
    limit: int
    offset: int


class DatasetShardOut(BaseModel):
    """A committed shard file of a dataset."""

    index: int
    file: str = Field(description="file name in the dataset directory")
    uri: str = Field(description="where the workers wrote it")
    download: str = Field(description="API path of the Parquet file")
    rows: int
    size_bytes: int


class ArrowField(BaseModel):
    """A column of the dataset's Parquet files."""

    name: str
    type: str = Field(description="the Arrow type as Arrow prints it")


class DatasetOut(BaseModel):
    """What a synthesis job wrote: rows, their solve status, the committed shards and their schema."""

    id: str
    job_state: RunState
    rows: int
    status_counts: dict[str, int] = Field(description="rows per solve status (ok, infeasible, degenerate, failed)")
    shards: list[DatasetShardOut]
    arrow_schema: list[ArrowField]
    metadata: dict[str, Any] = Field(
        description="the dataset's schema metadata: system, state/input/parameter names, θ_nom, dt, N, solver "
        "options, code version (keys as the writing code version had them)"
    )


class HistogramOut(BaseModel):
    """Counts of one quantity in equal-width bins."""

    name: str = Field(description="a state name, iterations or solve_time_s")
    unit: str
    edges: list[float] = Field(description="bins + 1 increasing edges (one value repeated when all samples agree)")
    counts: list[int] = Field(description="samples per bin")


class HistogramsOut(BaseModel):
    """Where a dataset's states were sampled (every row) and what the solves cost (ok rows)."""

    id: str
    rows: int
    accepted: int
    states: list[HistogramOut]
    solve: list[HistogramOut]


class SystemOut(BaseModel):
    """A registered system: its states, inputs and MPC parameters θ."""

    system: str
    state_names: list[str]
    state_units: list[str]
    input_names: list[str]
    input_units: list[str]
    parameter_names: list[str]
    parameter_units: list[str]
    theta_nominal: list[float] = Field(description="θ_nom, one value per parameter")
    theta_bound: list[float] = Field(description="the tuning range θ_nom ± bound, one value per parameter")
    u_min: list[float]
    u_max: list[float]


class HealthOut(BaseModel):
    """The service answers."""

    status: Literal["ok"]
    version: str = Field(description="the code version")


class EpochRecord(BaseModel):
    """One epoch of one network's training."""

    network: Literal["action", "sensitivity"] = Field(description="Ũ (action) or G̃ (sensitivity)")
    epoch: int
    train_loss: float
    val_loss: float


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


class TrainingCreate(TrainingSettings, Strict):
    """A training run on a dataset (the dataset of a synthesis job, by its id): the settings of
    the training (:class:`workers.training.TrainingSettings`), which dataset, and whether to follow it."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    dataset_id: str = Field(pattern=ID_PATTERN, description="id of the dataset (= its synthesis job)")
    follow: bool = Field(
        False, description="on a running job: retrain as new shards commit, one model version per round"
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


# -- studies ------------------------------------------------------------------------------

StudyStateName = Literal["open", "closed"]
TrialStatusName = Literal["pending", "completed", "failed", "abandoned"]


class StudyParameter(Strict):
    """One tuned parameter of a study: its search range and where the search starts."""

    model_config = ConfigDict(allow_inf_nan=False)
    name: str = Field(description="an MPC parameter of the system", examples=["M"])
    lower: float = Field(description="lower bound, below upper")
    upper: float
    initial: float | None = Field(None, description="first trial's value; default θ_nom (always set in a response)")


class StudyCreate(TurboOptions, Strict):
    """A tuning study; parameters default to every MPC parameter within the paper's bounds, the
    TuRBO options (:class:`workers.turbo.TurboOptions`) to the system's where it sets them."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)
    system: SystemName
    model_id: str | None = Field(
        None,
        pattern=ID_PATTERN,
        description="the model whose θ is tuned (GET /models), of the study's system; robots fetch its policy",
    )
    parameters: list[StudyParameter] | None = Field(
        None,
        min_length=1,
        max_length=64,
        description="MPC parameters of the system, each named once, lower < initial < upper (else 422)",
    )
    strategy: Strategy = "turbo"
    seed: JsonInt = Field(0, ge=0, le=INT32_MAX)
    # the two TuRBO options a system sets (workers.systems.defaults.StudyDefaults): None is the system's
    length_init: float | None = Field(
        None, gt=0, le=1.6, description="TuRBO's initial base length; default: the system's"
    )
    failure_tolerance: Bounded(1, 100) | None = Field(
        None, description="non-improvements that halve L; default: the system's, else ceil(max(4, d))"
    )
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
        """The study as the tuning engine stores it: the TuRBO options under ``settings``, every
        default the system sets filled in."""
        defaults = get_system(self.system).study
        spec = self.model_dump(exclude=set(TurboOptions.model_fields))
        if spec["failure_reward"] is None:
            spec["failure_reward"] = defaults.failure_reward
        spec["parameters"] = None if self.parameters is None else [p.model_dump() for p in self.parameters]
        options = TurboOptions.from_record(self.model_dump(exclude={"length_init", "failure_tolerance"}))
        system_set = {"length_init": defaults.length_init, "failure_tolerance": defaults.failure_tolerance}
        given = {k: getattr(self, k) for k in system_set if getattr(self, k) is not None}
        spec["settings"] = options.model_copy(update={**system_set, **given}).model_dump()
        return spec


MAX_BATCH = 64
"""Most robots one ask may be for (services.tuning.MAX_BATCH)."""
RobotId = Annotated[str, Field(min_length=1, max_length=200, description="a robot of the asking client")]
RobotList = Annotated[list[RobotId], Field(min_length=1, max_length=MAX_BATCH, json_schema_extra={"uniqueItems": True})]


class AskIn(Strict):
    """Who asks for the next θ, and for how many robots.

    One pending trial per robot of a client: asking again for a robot that has one returns it
    (its lease renewed), so a retried ask returns the same batch; a robot whose trial was told
    gets a new one. The new trials of one ask come from one GP fit (batch Thompson sampling:
    one posterior sample per robot over the same candidates, each taking its best candidate not
    taken before), distinct from each other and from every pending trial; a Sobol study gives
    consecutive Sobol points."""

    client_id: str = Field(
        min_length=1,
        max_length=200,
        description="who asks: one robot, or the client of the robots named in robots",
    )
    q: Bounded(1, MAX_BATCH) = Field(
        1,
        description="how many robots this ask is for (q trials, distinct θ); with robots, default their number",
    )
    robots: RobotList | None = Field(
        None,
        description="the robots, q distinct ids: trial i of the answer runs on robots[i] (else 422); "
        "default: the client itself for q = 1, else '<client_id>#1' … '<client_id>#q'",
        examples=[["cartpole-1", "cartpole-2"]],
    )

    @model_validator(mode="before")
    @classmethod
    def _q_from_robots(cls, data: Any) -> Any:
        if isinstance(data, dict) and "q" not in data and isinstance(data.get("robots"), list):
            return {**data, "q": len(data["robots"])}
        return data

    @field_validator("robots")
    @classmethod
    def _distinct_q_robots(cls, robots: list[str] | None, info: ValidationInfo) -> list[str] | None:
        if robots is None:
            return None
        twice = sorted({r for r in robots if robots.count(r) > 1})
        if twice:
            raise ValueError(f"each robot once; named twice: {', '.join(twice)}")
        q = info.data.get("q")
        if q is not None and len(robots) != q:
            raise ValueError(f"q = {q} needs {q} robots, not {len(robots)}")
        return robots

    def robot_ids(self) -> list[str]:
        """The robots, one per trial of the answer, in its order."""
        if self.robots is not None:
            return list(self.robots)
        return [self.client_id] if self.q == 1 else [f"{self.client_id}#{i}" for i in range(1, self.q + 1)]


RequestId = Annotated[
    str | None, Field(None, max_length=200, description="fixed before the first try: a repeat with it is a no-op")
]


class TellReward(Strict):
    """An episode that ran: its reward."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    reward: float = Field(description="the episode's reward (finite)", examples=[0.82])
    request_id: RequestId = None


class TellFailed(Strict):
    """An episode that crashed: recorded with the study's failure reward."""

    @field_validator("failed")
    @classmethod
    def _crashed(cls, failed: bool) -> bool:
        if not failed:
            raise ValueError("a tell without a crash gives the reward instead")
        return failed

    failed: StrictBool = Field(json_schema_extra={"const": True}, description="true: the episode crashed")
    reason: str | None = Field(None, max_length=2000, description="what happened, for people")
    request_id: RequestId = None


TellIn = Annotated[TellReward | TellFailed, Field(description="exactly one of a reward or failed: true")]
"""An episode's outcome."""


class TrialTheta(FromRow):
    """A trial and its θ (the fields every trial answer starts with)."""

    trial_id: int = Field(description="the trial to tell the reward of")
    theta: dict[str, float] = Field(description="parameter name → value", examples=[{"M": 0.55, "m_add": 0.1}])


class AskedTrial(TrialTheta):
    """The θ for one robot's next episode."""

    robot_id: str = Field(description="the robot that runs it")


class AskOut(AskedTrial):
    """The θ for the robot's next episode: trial_id, theta and robot_id are those of the first
    robot; trials holds one per robot of the ask, in the order of its robots (one for q = 1)."""

    trials: list[AskedTrial] = Field(description="one trial per robot asked for, distinct θ, in the robots' order")


class TrialOut(TrialTheta):
    """A trial: the θ one episode ran with and its outcome."""

    status: TrialStatusName
    reward: float | None = Field(description="the measured reward, or the study's failure reward for a crash")
    failure_reason: str | None
    client_id: str = Field(description="who asked for it (or told it by hand)")
    robot_id: str = Field(description="the robot that runs it: one of the robots of the ask, else the client")
    created_at: UtcDatetime
    finished_at: UtcDatetime | None


class BestOut(TrialTheta):
    """The told trial with the highest reward."""

    reward: float


class StudySettings(TurboSettings):
    """The TuRBO settings a study runs with (the request's, else the system's defaults; the
    plateau is the study's failure reward)."""

    model_config = ConfigDict(json_schema_serialization_defaults_required=True)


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


class StudySummaryOut(FromRow):
    """A study in a list: its trial counts and best reward."""

    id: str
    system: str
    model_id: str | None
    strategy: Strategy
    state: StudyStateName
    created_at: UtcDatetime
    trials: int = Field(description="trials asked")
    told: int = Field(description="trials with a reward (a crash counts)")
    failed: int = Field(description="trials told as crashed")
    best_reward: float | None


class StudyOut(FromRow):
    """A study with every trial, the best one and the trust region."""

    id: str
    system: str
    model_id: str | None
    strategy: Strategy
    seed: int
    state: StudyStateName
    created_at: UtcDatetime
    parameters: list[StudyParameter]
    settings: StudySettings
    failure_reward: float
    nominal: dict[str, float] = Field(description="θ_nom of every MPC parameter of the system")
    trust_region: TrustRegionOut | None
    best: BestOut | None
    trials: list[TrialOut]


# -- trials told by hand (POST /studies/{id}/trials) ----------------------------------------------

ThetaIn = Annotated[
    dict[Annotated[str, Field(min_length=1, max_length=64)], float],
    Field(
        min_length=1,
        max_length=64,
        description="every tuned parameter of the study by name, each within its bounds (else 422)",
        examples=[{"M": 0.55, "m_add": 0.1}],
    ),
]
ManualClientId = Annotated[
    str, Field(min_length=1, max_length=200, description="who ran the episode, shown as the trial's client")
]


class AddTrialReward(TellReward):
    """A θ tried by hand and the reward its episode gave."""

    theta: ThetaIn
    client_id: ManualClientId = "manual"


class AddTrialFailed(TellFailed):
    """A θ tried by hand whose episode crashed: recorded with the study's failure reward."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    theta: ThetaIn
    client_id: ManualClientId = "manual"


AddTrialIn = Annotated[
    AddTrialReward | AddTrialFailed,
    Field(description="a θ and exactly one of its reward or failed: true; a repeat of its request_id is a no-op"),
]
"""A trial run outside ask/tell, told to the study as if it had been asked."""
