"""What a system sets for the generic pipeline beyond its OCP: the networks that learn its MPC,
the settings of a study that tunes it, and the sizes of its synthesis benchmark. Every
system declares all three (checked when it is registered), so no generic code falls back to
another system's choices. A campaign's targets, budget and recipe (:mod:`workers.campaign`) have
generic defaults that a system may set for itself."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pydantic import Field

from workers.settings import Bounded, JsonInt, Settings

SamplingMode = Literal["uniform", "closed_loop", "policy", "task"]
"""How a synthesis job draws its states (see :attr:`workers.job.Sampling.sampling`)."""

FirstSampling = Literal["uniform", "closed_loop", "task"]
"""The sampling modes of a campaign's round 0, which has no trained policy to drive runs."""

DRIVEN = ("policy", "task")
"""The sampling modes whose runs a trained policy drives in a campaign's later rounds."""


@dataclass(frozen=True)
class NetworkSettings:
    """One MLP of the policy."""

    hidden: tuple[int, ...]
    """Widths of the hidden layers."""
    activation: str = "tanh"
    """tanh | relu | gelu | relu-tanh (the paper's mix: ReLU, then tanh; see
    :func:`workers.policy.layer_activations`)."""
    lr: float = 3e-3
    """AdamW learning rate (cosine-decayed to 5% over the epochs)."""
    skip: bool = False
    """Add a linear map of the input to the output (zero at the start). Not in the paper: it lets
    a small dataset fix the local linear feedback that balancing needs, which the layers alone
    learn only from many samples near the equilibrium."""


@dataclass(frozen=True)
class NetworkDefaults:
    """The networks a training of the system gets where its request leaves them unset."""

    action: NetworkSettings
    """Ũ(s) ≈ u*_0(s; θ_nom)."""
    sensitivity: NetworkSettings
    """G̃(s) ≈ ∂u*_0/∂θ(s; θ_nom)."""


@dataclass(frozen=True)
class StudyDefaults:
    """A tuning study's settings for the system, used where a study request leaves them out."""

    length_init: float
    """TuRBO's initial base length L of the trust region in the unit cube."""
    failure_tolerance: int | None
    """Consecutive non-improvements that halve L; None: ceil(max(4, d))."""
    failure_reward: float
    """Reward recorded for a crashed episode."""


@dataclass(frozen=True)
class BenchmarkSizes:
    """How ``bench/synthesis.py`` measures the system's synthesis rate on two workers."""

    samples: int
    """Samples of the 1-worker phase (the 2-worker phase solves twice as many)."""
    fd_samples: int
    """Samples of the all-checked finite-difference phase."""
    shard_size: int
    """Samples per shard in every phase."""
    split_samples: int
    """Samples of the where-IPOPT's-time-goes measurement."""
    target_rate: float
    """Accepted samples per core-hour the synthesis should reach."""
    reference: str
    """What the reference rate is (printed with the ratio)."""
    reference_rate: float
    """The reference's accepted samples per core-hour."""


class CampaignTargets(Settings):
    """When the policy is worth tuning, measured on the test instances."""

    crash_free: float = Field(0.95, ge=0.0, le=1.0)
    """Share of test instances the policy keeps from crashing through the whole task, told θ_nom."""
    success_true: float = Field(0.9, ge=0.0, le=1.0)
    """Share of test instances on which the task succeeds, told the instance's true θ."""
    gain_above: float | None = 0.0
    """The adaptation gain (told the true θ minus told θ_nom, paired per instance) must have its
    95 % bootstrap interval's lower end above this; None: no target on it (a system whose task
    does not depend on θ enough to show one)."""
    nominal_margin: float | None = None
    """The policy's reward on the nominal plant, told θ_nom, must be at least the expert's minus
    this (in the task's reward units): the expert is the MPC as a robot of the system's policy
    structure would apply a perfect imitation of it, on the same noise; None: no target on it."""


class CampaignBudget(Settings):
    """What a campaign may spend before it stops."""

    core_hours: float = Field(5.0, gt=0.0, le=10_000.0)
    """Core-hours of synthesis and training, summed from the shard and training records."""
    max_rounds: JsonInt = Field(6, ge=1, le=100)
    """Rounds of label, train, select, validate."""
    max_samples: JsonInt = Field(200_000, ge=1, le=50_000_000)
    """Samples labelled over all rounds."""


class CampaignRecipe(Settings):
    """How each round labels and trains (a system's default: :attr:`System.campaign_recipe`)."""

    first_samples: dict[FirstSampling, Bounded(1, 10_000_000)] = Field({"task": 2000}, min_length=1)
    """Round 0's synthesis jobs: samples per kind of sampling, one job each, all driven by the
    expert (the MPC). task: its own task runs on random plants; closed_loop: its noisy runs from
    random states; uniform: states uniform in the region."""
    round_samples: dict[SamplingMode, Bounded(1, 10_000_000)] = Field({"task": 1000}, min_length=1)
    """Each later round's jobs, samples per kind: task and policy runs are driven by the best policy
    so far and labelled by the expert (DAgger), along the task or from random states; uniform and
    closed_loop as in round 0."""
    rollout_steps: JsonInt = Field(100_000, ge=1, le=100_000)
    """task: OCP intervals per task run, the whole task when at least its length (JobSpec.rollout_steps)."""
    whole_task_share: float = Field(0.0, ge=0.0, le=1.0)
    """task, with rollout_steps shorter than the task: share of the task runs that run the whole
    task (JobSpec.whole_task_share); a whole run needs a shard_size of at least the task's length."""
    run_steps: JsonInt = Field(40, ge=1, le=100_000)
    """closed_loop, policy: samples per run before a fresh random state is drawn."""
    focus_share: float = Field(0.5, ge=0.0, le=1.0)
    """Share of a later round's task runs on the probe plants where the last round's model failed
    (crashed, missed the task, or had the worst quarter of rewards); the others on random plants."""
    probe_instances: JsonInt = Field(20, ge=0, le=1000)
    """Fresh random plants per round on which the round's model runs the task, to find where the
    next round's task runs focus (never the selection or test plants); 0: no focus."""
    shard_size: JsonInt = Field(200, ge=1, le=100_000)
    """Samples per shard of the rounds' synthesis jobs."""
    seeds: JsonInt = Field(2, ge=1, le=16)
    """Trainings per round (seeds 0 … k−1), of which the selection instances pick one."""
    epochs: JsonInt = Field(400, ge=1, le=100_000)
    """Upper bound on each training's epochs per network (early stopping)."""
    batch_size: JsonInt = Field(512, ge=1, le=1_000_000)
    """Each training's batch size."""
    warm_start: float | None = Field(0.25, gt=0.0, le=1.0)
    """A later round's trainings start from the best model so far (its weights and normalisation;
    each seed keeps its own split and batches) and run at most this share of ``epochs``: the data
    grows by a round's samples, so the model needs fitting again, not learning anew. None: from
    scratch with ``epochs``, as in round 0."""
    sobolev_weight: float = Field(0.0, ge=0.0, le=1e3)
    """Each training's Sobolev weight (TrainingSettings.sobolev_weight)."""
    sensitivity_smoothness: float = Field(0.0, ge=0.0, le=1e3)
    """Each training's smoothness of G̃'s correction (TrainingSettings.sensitivity_smoothness)."""
    selection_instances: JsonInt = Field(20, ge=1, le=1000)
    """Random plants that pick among the seeds."""
    test_instances: JsonInt = Field(100, ge=1, le=1000)
    """Random plants the figures are reported on, which took no part in any choice."""
    nominal_episodes: JsonInt = Field(2, ge=1, le=64)
    """Episodes of the whole task on the nominal plant, with the robot's noise, whose mean reward is
    the nominal reward that the target compares: the model's and the expert's, on the same noise
    (each of the expert's costs about one whole task run of synthesis)."""
