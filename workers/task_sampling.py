"""Task sampling: the system's own episode task (its start, its setpoints, a robot's noise) run on
random plant instances, every control step of the expert a sample, each solve continued from the
step before.

Driven by the expert (the receding-horizon MPC told θ_nom), the samples are the states the task
visits, at a continued solve's price instead of a multi-start's. Driven by a trained policy
(``policy_model``: DAgger along the task), the policy runs at its card's period and structure,
told θ_nom or the plant's true θ, and the expert labels every state it sees once per OCP interval:
the states the policy's own errors take it to. Labels are always at θ_nom, the networks' point of
expansion; the plants differ so that the runs leave the nominal trajectory as a real robot's do.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import numpy as np

from workers.episode import EpisodeNoise, Policy
from workers.errors import PaampcError
from workers.job import ShardSpec
from workers.model_card import load_model_card
from workers.mpc import MpcPolicy
from workers.ocp import ParametricOcp
from workers.plant import Plant
from workers.policy import AmpcPolicy
from workers.sample import SampleResult, SampleStatus, compare_with_multistart, label_solution, sample_rng
from workers.tasks import EpisodeTask

NOMINAL_SHARE = 0.25
"""Share of a task job's episodes on the nominal plant; the others run on a random instance
(uniform in θ_nom ± the tuning bounds, :meth:`System.random_instance`)."""

TOLD_TRUE_SHARE = 0.5
"""DAgger along the task: share of episodes in which the driving policy is told the plant's true θ
(the others: θ_nom), so the data cover both what tuning starts from and where it goes."""


class _BudgetSpent(PaampcError):
    """Ends an episode from inside its policy: the shard has all its samples (or must stop)."""


class _LabellingPolicy:
    """The policy an episode runs: the expert labels every ``every``-th state the policy is given;
    the input applied is the expert's, or the driver's when there is one."""

    def __init__(
        self,
        ocp: ParametricOcp,
        expert: MpcPolicy,
        driver: Policy | None,
        every: int,
        budget: int,
        check_fraction: float,
        check_rng: np.random.Generator,
        should_stop: Callable[[], bool] | None,
    ) -> None:
        self.ocp, self.expert, self.driver, self.every = ocp, expert, driver, every
        self.budget, self.should_stop = budget, should_stop
        self.check_fraction, self.check_rng = check_fraction, check_rng
        self.samples: list[SampleResult] = []
        self.step = 0

    def __call__(self, seen: np.ndarray) -> np.ndarray:
        u_expert = None
        if self.step % self.every == 0:
            if len(self.samples) >= self.budget or (self.should_stop is not None and self.should_stop()):
                raise _BudgetSpent
            u_expert = self.expert(seen)
            self.samples.append(self._label(seen))
        self.step += 1
        if self.driver is not None:
            return self.driver(seen)
        return u_expert  # type: ignore[return-value]

    def _label(self, seen: np.ndarray) -> SampleResult:
        sol = self.expert.previous
        assert sol is not None
        checked = bool(self.check_rng.random() < self.check_fraction)
        try:
            sample = label_solution(self.ocp, sol, check_fd=checked)
        except Exception as exc:  # a solver crash is this sample's status, not the shard's failure
            failed = SampleStatus.FAILED
            return SampleResult(np.asarray(seen, float), failed, "exception", error=repr(exc), solver=sol.solver)
        sample.continued = self.expert.continued
        if checked:
            compare_with_multistart(self.ocp, sample, self.expert.seed)
        return sample


SETPOINT_LEAD_S = 0.1
"""A short task episode starts this long [s] before one of the task's setpoint changes."""
CRASH_MARGIN_S = 1.0
"""An episode through the phase where a model crashed runs this long [s] past the crash."""


def crash_phase(task: EpisodeTask, crash_s: float) -> tuple[float, float]:
    """(start, length) [s] of the piece of the task that led to a crash at ``crash_s``: from just
    before the last setpoint change before it (the task's start if none) to a little past it."""
    before = [t for t in task.setpoint_changes() if t <= crash_s]
    start = max(0.0, before[-1] - SETPOINT_LEAD_S) if before else 0.0
    return start, min(task.duration_s, crash_s + CRASH_MARGIN_S) - start


def _run_episode(
    task: EpisodeTask, plant: Plant, policy: Policy, length_s: float, noise: EpisodeNoise, rng: np.random.Generator
) -> None:
    """The whole task when ``length_s`` covers it; else ``length_s`` of it from just before one of
    its setpoint changes (drawn from ``rng``), at rest at the setpoint before the change with the
    task's initial spread: short episodes sample what is hard in a task (the turns) densely."""
    changes = task.setpoint_changes()
    if length_s >= task.duration_s or not changes:
        task.run(plant, policy, noise=noise, rng=rng)
        return
    t0 = float(changes[rng.integers(len(changes))]) - SETPOINT_LEAD_S
    task.run(plant, policy, duration_s=length_s, noise=noise, rng=rng, start_s=t0)


def task_samples(
    spec: ShardSpec, ocp: ParametricOcp, should_stop: Callable[[], bool] | None = None
) -> list[SampleResult]:
    """The samples of one task-sampling shard, in order: episodes of the system's task one after
    another (whole, or short around a setpoint change: ``rollout_steps``, ``whole_task_share``;
    on a focus plant with a crash time, through the phase that led to it; the last one cut where
    the shard is full). Episode e starts at the shard's
    sample index k_e, and (seed, k_e) fix its plant, its noise and its multi-start seeds, so a
    retried shard reproduces its rows."""
    job, system = spec.job, ocp.system
    task = system.task()
    card = load_model_card(job.policy_model, job.system, field="policy_model") if job.policy_model else None
    control_dt = card.control_dt if card is not None else ocp.settings.dt
    every = max(1, round(ocp.settings.dt / control_dt))
    samples: list[SampleResult] = []
    while len(samples) < spec.n_samples:
        rng = sample_rng(job.seed, spec.first_sample + len(samples))
        crash_s = None
        if job.focus_plants and rng.random() < job.focus_share:
            j = rng.integers(len(job.focus_plants))
            theta_true = np.asarray(job.focus_plants[j], float)
            crash_s = job.focus_crash_s[j] if job.focus_crash_s else None
        elif rng.random() < NOMINAL_SHARE:
            theta_true = system.theta_nominal
        else:
            theta_true = system.random_instance(rng)
        driver = None
        if card is not None:
            policy, told = AmpcPolicy(card), theta_true if rng.random() < TOLD_TRUE_SHARE else None
            driver = lambda s, p=policy, t=told: p(s, t)  # noqa: E731
        labeller = _LabellingPolicy(
            ocp,
            MpcPolicy(ocp, seed=int(rng.integers(0, 2**31 - 1))),
            driver,
            every,
            spec.n_samples - len(samples),
            job.check_fraction,
            np.random.default_rng(rng.integers(0, 2**63 - 1)),
            should_stop,
        )
        plant = Plant(system, theta_true, control_dt=control_dt)
        length_s = job.rollout_steps * ocp.settings.dt
        if job.whole_task_share > 0 and rng.random() < job.whole_task_share:
            length_s = task.duration_s
        with contextlib.suppress(_BudgetSpent):
            if crash_s is None:
                _run_episode(task, plant, labeller, length_s, system.episode_noise, rng)
            else:
                start_s, length_s = crash_phase(task, crash_s)
                task.run(plant, labeller, duration_s=length_s, noise=system.episode_noise, rng=rng, start_s=start_s)
        samples += labeller.samples
        if not labeller.samples or (should_stop is not None and should_stop()):
            break
    return samples
