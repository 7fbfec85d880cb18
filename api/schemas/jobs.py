"""The contract of synthesis jobs and their datasets: POST /jobs, a job, its shards, a dataset."""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    field_validator,
    model_validator,
)

from api.schemas.common import (
    ID_PATTERN,
    MAX_SHARDS,
    FromRow,
    Strict,
    SystemName,
    UtcDatetime,
    registered_system,
)
from services.models import RunState
from workers.job import JobSpec, Sampling
from workers.settings import JsonInt, plain_descriptions
from workers.systems import SolverOverrides, get_system


class Region(Strict):
    """Box of initial states, one entry per state of the system, in its units."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    lower: list[float] = Field(description="lower corner")
    upper: list[float] = Field(description="upper corner, strictly above lower, upper - lower finite")

    @model_validator(mode="after")
    def _ordered(self) -> Region:
        if len(self.lower) != len(self.upper):
            raise ValueError("lower and upper need the same number of values")
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True)):
            if not lo < hi:
                raise ValueError(f"entry {i}: lower {lo} must be below upper {hi}")
            # a state is sampled as lower + u (upper - lower): an infinite width fails every shard
            if not math.isfinite(hi - lo):
                raise ValueError(f"entry {i}: upper - lower must be finite; {hi:g} - {lo:g} overflows")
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
    error: str | None = Field(
        description='why the job failed; while it runs, what it waits for ("waiting for space in the dataset store: …")'
    )
    cancel_requested: bool
    created_at: UtcDatetime
    started_at: UtcDatetime | None
    finished_at: UtcDatetime | None
    dataset_id: str = Field(description="the dataset the job writes (GET /datasets/{id})")
    progress: JobProgressOut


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
