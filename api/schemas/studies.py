"""The contract of tuning studies: POST /studies, ask, tell, trials told by hand, a study."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    ValidationInfo,
    field_validator,
    model_validator,
)

from api.schemas.common import (
    ID_PATTERN,
    FromRow,
    Label,
    Strategy,
    Strict,
    SystemName,
    Text,
    UtcDatetime,
    registered_system,
)
from workers.settings import INT32_MAX, Bounded, JsonInt
from workers.systems import get_system
from workers.turbo import TurboOptions, TurboSettings

StudyStateName = Literal["open", "closed"]
TrialStatusName = Literal["pending", "completed", "failed", "abandoned"]


class StudyParameter(Strict):
    """One tuned parameter of a study: its search range and where the search starts."""

    model_config = ConfigDict(allow_inf_nan=False)
    name: Label = Field(max_length=64, description="an MPC parameter of the system", examples=["M"])
    lower: float = Field(description="lower bound, below upper")
    upper: float = Field(description="upper bound; upper - lower is finite")
    initial: float | None = Field(None, description="first trial's value; default θ_nom (always set in a response)")

    @model_validator(mode="after")
    def _finite_width(self) -> StudyParameter:
        # θ is lower + x (upper - lower) for x in the unit cube: an infinite width gives robots a null θ
        if not math.isfinite(self.upper - self.lower):
            raise ValueError(f"upper - lower must be finite; {self.upper:g} - {self.lower:g} overflows")
        return self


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
    warm_start: list[Annotated[str, Field(pattern=ID_PATTERN)]] = Field(
        [],
        max_length=16,
        json_schema_extra={"uniqueItems": True},
        description="studies of the same system (tuning at least this study's parameters) whose told trials give a "
        "TuRBO study a head start: a simulation's, a sibling robot's; copied now, never the study's own trials "
        "(unknown: 404; another system, a Sobol or Optuna study, or under two told trials within the bounds: 422)",
    )

    @field_validator("system")
    @classmethod
    def _known_system(cls, value: str) -> str:
        return registered_system(value)

    @field_validator("warm_start")
    @classmethod
    def _each_source_once(cls, value: list[str]) -> list[str]:
        if len(set(value)) != len(value):
            raise ValueError("a study is named twice")
        return value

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
RobotId = Annotated[Label, Field(min_length=1, max_length=200, description="a robot of the asking client")]
RobotList = Annotated[list[RobotId], Field(min_length=1, max_length=MAX_BATCH, json_schema_extra={"uniqueItems": True})]


class AskIn(Strict):
    """Who asks for the next θ, and for how many robots.

    One pending trial per robot of a client: asking again for a robot that has one returns it
    (its lease renewed), so a retried ask returns the same batch; a robot whose trial was told
    gets a new one. The new trials of one ask come from one GP fit (batch Thompson sampling:
    one posterior sample per robot over the same candidates, each taking its best candidate not
    taken before), distinct from each other and from every pending trial; a Sobol study gives
    consecutive Sobol points."""

    client_id: Label = Field(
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
    Label | None, Field(None, max_length=200, description="fixed before the first try: a repeat with it is a no-op")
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
    reason: Text | None = Field(None, max_length=2000, description="what happened, for people")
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


class CrashBudgetOut(BaseModel):
    """The study's crash budget (settings.max_crashes) and what is left of it."""

    max_crashes: int = Field(description="crashed episodes the study may spend")
    crashes: int = Field(description="trials told as crashed so far (every one is recorded, past the budget too)")
    left: int = Field(description="crashes left before the budget is spent; 0 once it is")
    spent: bool = Field(
        description="the budget is spent: suggestions stay where no crash was seen (the constraint GP decides)"
    )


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
    crash_budget: CrashBudgetOut | None = Field(description="None: the study set no max_crashes")
    warm_start: list[str] = Field(description="the studies whose told trials gave this one its head start")
    source_trials: int = Field(description="their told trials within this study's bounds, the head start's data")
    best: BestOut | None
    trials: list[TrialOut]


# -- trials told by hand (POST /studies/{id}/trials) ----------------------------------------------

ThetaIn = Annotated[
    dict[Annotated[Label, Field(min_length=1, max_length=64)], float],
    Field(
        min_length=1,
        max_length=64,
        description="every tuned parameter of the study by name, each within its bounds (else 422)",
        examples=[{"M": 0.55, "m_add": 0.1}],
    ),
]
ManualClientId = Annotated[
    Label, Field(min_length=1, max_length=200, description="who ran the episode, shown as the trial's client")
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
