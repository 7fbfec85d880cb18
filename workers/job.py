"""What a synthesis job computes, from the REST request to the shard task: one :class:`JobSpec`,
cut into :class:`ShardSpec` s. Every field of a job is declared here once (:class:`Sampling`
holds those a request shares); the REST schema, the CLI, the job store and ``dataset.json`` take
theirs from these classes."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field, field_validator

from workers.errors import InvalidInputError
from workers.model_card import load_model_card
from workers.ocp import residual_band
from workers.settings import INT32_MAX, JsonInt, Settings
from workers.systems import get_system
from workers.systems.base import SamplingRegion, System
from workers.systems.defaults import SamplingMode

Box = tuple[tuple[float, ...], tuple[float, ...]]
"""(lower, upper) corners of a sampling box, one entry per state."""


class Sampling(Settings):
    """How many samples a synthesis job draws, how, and how many it checks: the fields a job's
    request (``api.schemas.JobCreate``), ``paampc synth`` and :class:`JobSpec` share."""

    samples: JsonInt = Field(gt=0, le=50_000_000)
    """Number of sampled states (rows) of the dataset."""
    shard_size: JsonInt = Field(100, gt=0, le=100_000)
    """Samples per shard (the last one may be smaller); at most 10,000 shards a job."""
    seed: JsonInt = Field(0, ge=0, le=INT32_MAX)
    """Seed of the whole job; with a sample's global index it fixes that sample."""
    check_fraction: float = Field(0.05, ge=0.0, le=1.0)
    """Share of samples whose sensitivities are checked against finite differences of re-solves."""
    sampling: SamplingMode = "uniform"
    """uniform: every state uniform in the region. closed_loop: states along noisy closed-loop
    runs of the MPC itself, where its policy will be used. policy: runs driven by a trained
    model's π(s, θ_nom), labelled by the MPC (DAgger: the states the learned policy's own errors
    take it to). task: whole episodes of the system's task (start, setpoints, a robot's noise) on
    nominal and random plants, driven by the MPC, or by a trained model (DAgger along the task),
    every OCP interval a sample continued from the one before (:mod:`workers.task_sampling`);
    the region does not apply, and ``rollout_steps`` shorter than the task starts each episode
    just before one of its setpoint changes (the turns)."""
    rollout_steps: JsonInt = Field(40, ge=1, le=100_000)
    """closed_loop, policy: samples (control steps) per run before a fresh state is drawn. task:
    OCP intervals per episode; the whole task when it is at least the task's length."""
    whole_task_share: float = Field(0.0, ge=0.0, le=1.0)
    """task, with ``rollout_steps`` shorter than the task: share of the episodes that run the whole
    task all the same (the others: the short ones around a setpoint change), so that one job holds
    both a task's long stretches and its turns."""
    warm_start: bool = False
    """closed_loop, policy: solve each later sample of a run from the solution before it, shifted
    by one interval, and by the multi-start only where that fails (task sampling always does). Much
    cheaper where solves are dear (the wheelbot); where the OCP has several local optima (the
    cartpole's swing-up) a run keeps to the branch it is on, which the checks count."""


class JobSpec(Sampling):
    """A synthesis job: which samples, from where, how solved and how checked."""

    system: str
    """Registered system name."""
    region: Box | None = None
    """Sampling box; None: the system's default region."""
    policy_model: str | None = None
    """policy, task: the model (directory or model.json) whose π(s, θ_nom) drives the runs."""
    focus_plants: tuple[tuple[float, ...], ...] = ()
    """task: true θ of plants to run a share of the episodes on (a campaign's: where the last
    round's model failed); each such episode draws one of them."""
    focus_share: float = Field(0.0, ge=0.0, le=1.0)
    """task: share of the episodes on ``focus_plants`` (the others: nominal and random plants)."""
    focus_crash_s: tuple[float | None, ...] = ()
    """task: per plant of ``focus_plants``, the task time [s] at which the last model crashed there
    (None: it did not); its episodes then run from just before the setpoint change before that
    time to a little past it, the phase that failed. Empty: every focused episode as the others."""
    solver_options: tuple[tuple[str, bool | int | float | str], ...] = ()
    """Overrides of the system's :class:`OcpSettings` as sorted (name, value) pairs (JSON and
    REST: ``options``, a mapping)."""

    def __init__(self, system: str, samples: int, **fields: Any) -> None:
        super().__init__(system=system, samples=samples, **fields)

    @field_validator("solver_options", mode="before")
    @classmethod
    def _sorted_options(cls, value: Any) -> tuple:
        # sorted and hashable whatever the caller passed: the OCP cache is keyed by them
        return tuple(sorted(dict(value).items()))

    @field_validator("region", mode="before")
    @classmethod
    def _box(cls, value: Any) -> Any:
        if isinstance(value, Mapping):  # the REST's and the job store's {"lower": [...], "upper": [...]}
            value = (value["lower"], value["upper"])
        return None if value is None else (tuple(value[0]), tuple(value[1]))

    def validate(self) -> None:
        """Raise :class:`InvalidInputError` (with the field) for a job that cannot run on its system."""
        system = get_system(self.system)
        self.sampling_region(system)
        if self.sampling == "policy" and self.policy_model is None:
            raise InvalidInputError("policy_model", "policy sampling needs the model that drives the runs")
        if self.sampling not in ("policy", "task") and self.policy_model is not None:
            raise InvalidInputError("policy_model", "is given only with sampling policy or task")
        unknown = sorted(set(dict(self.solver_options)) - set(system.ocp_settings.as_dict()))
        if unknown:
            raise InvalidInputError("options", f"unknown solver options: {', '.join(unknown)}")
        if dict(self.solver_options).get("bound_residual"):
            residual_band(system)
        if self.policy_model is not None:
            load_model_card(self.policy_model, self.system, field="policy_model")
        if any(len(theta) != len(system.theta_nominal) for theta in self.focus_plants):
            raise InvalidInputError("focus_plants", f"each plant needs {len(system.theta_nominal)} parameters")
        if self.focus_crash_s and len(self.focus_crash_s) != len(self.focus_plants):
            raise InvalidInputError("focus_crash_s", f"needs one entry per focus plant ({len(self.focus_plants)})")
        duration = system.task().duration_s
        if any(t is not None and not 0.0 <= t <= duration for t in self.focus_crash_s):
            raise InvalidInputError("focus_crash_s", f"each time lies within the task's {duration:g} s (or is null)")

    def sampling_region(self, system: System) -> SamplingRegion:
        """The validated sampling box of the job (the system's default for None)."""
        box = system.default_region if self.region is None else SamplingRegion(*self.region)
        box.validate(system.state_names)
        return box

    @property
    def n_shards(self) -> int:
        return math.ceil(self.samples / self.shard_size)

    def shard(self, job_id: str, index: int) -> ShardSpec:
        """The ``index``-th shard of this job, whose rows carry ``job_id``."""
        if not 0 <= index < self.n_shards:
            raise InvalidInputError("shard_index", f"must lie in [0, {self.n_shards})")
        return ShardSpec(job_id, self, index)

    def to_json(self) -> dict[str, object]:
        """The spec as JSON (``dataset.json``, the request hash). Fields added after the first
        release are written only where they differ from their defaults, so that a dataset written
        before them compares equal and resumes."""
        data: dict[str, object] = {
            "system": self.system,
            "samples": self.samples,
            "shard_size": self.shard_size,
            "seed": self.seed,
            "region": None if self.region is None else [list(self.region[0]), list(self.region[1])],
            "check_fraction": self.check_fraction,
            "sampling": self.sampling,
        }
        for name in _LATER_FIELDS:
            if getattr(self, name) != _DEFAULTS[name]:
                data[name] = getattr(self, name)
        if self.solver_options:
            data["options"] = dict(self.solver_options)
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> JobSpec:
        """Inverse of :meth:`to_json`; ignores the keys that are not the spec's (``job_id``).
        ``region`` may also be the REST's and the job store's ``{"lower": [...], "upper": [...]}``."""
        kwargs = {k: v for k, v in data.items() if k in cls.model_fields and k not in ("system", "samples")}
        kwargs["solver_options"] = dict(data.get("options") or {})
        return cls(data["system"], data["samples"], **kwargs)


_DEFAULTS = {name: f.default for name, f in JobSpec.model_fields.items()}
_LATER_FIELDS = (
    "rollout_steps",
    "policy_model",
    "warm_start",
    "focus_plants",
    "focus_share",
    "whole_task_share",
    "focus_crash_s",
)


@dataclass(frozen=True)
class ShardSpec:
    """What one shard task computes: a contiguous range of the job's global sample indices."""

    job_id: str
    """Dataset / job identifier the rows belong to."""
    job: JobSpec
    """The whole job."""
    shard_index: int
    """Position of the shard in the job (0-based)."""

    @property
    def first_sample(self) -> int:
        """Global index of the shard's first sample."""
        return self.shard_index * self.job.shard_size

    @property
    def n_samples(self) -> int:
        """Number of samples (rows) in the shard."""
        return min(self.job.shard_size, self.job.samples - self.first_sample)

    @property
    def shard_id(self) -> str:
        return f"{self.job_id}/{self.shard_index:06d}"


def closed_loop_noise(system: System) -> float:
    """Std of the Gaussian noise on the applied input in closed-loop and policy sampling [input
    units]: a sixth of the largest input bound, so that the runs visit the neighbourhood of the
    trajectories, not only the trajectories."""
    return float(np.max(np.abs(np.concatenate([system.u_min, system.u_max])))) / 6
