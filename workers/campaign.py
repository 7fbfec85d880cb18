"""What a campaign decides, with no records or files: its settings (targets, budget, recipe), the
instance sets it selects and reports on, the closed-loop evaluation of a policy on a set, and the
rule that ends it.

A campaign turns a system plugin into a policy worth tuning in rounds: label states (round 0 along
the expert's own task runs on random plants, later rounds along the current policy's: DAgger along
the task), train k seeds on everything so far, pick one on the *selection* instances, report it on
the *test* instances, which no choice ever sees (their seeds are disjoint by construction)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from workers.episode import Policy
from workers.model_card import ModelCard
from workers.mpc import MpcPolicy
from workers.ocp import ParametricOcp
from workers.plant import Plant
from workers.policy import AmpcPolicy, in_structure
from workers.settings import INT32_MAX, JsonInt, Settings
from workers.systems import CampaignBudget, CampaignRecipe, CampaignTargets, System, get_system

SELECTION, TEST, PROBE, NOMINAL = 1, 2, 3, 4
"""The instance sets, as the second entry of each instance's seed: never the same plant. A
round's probe set (its plants then also carry the round) finds where the next round's task runs
focus; the selection set picks among a round's seeds; the test set only reports. NOMINAL seeds
the noise of the nominal plant's episodes."""


def instance_seeds(campaign_seed: int, which: int, n: int, round: int | None = None) -> list[list[int]]:
    """The seeds of the n instances of set ``which``: [campaign_seed, which, i], a probe's
    [campaign_seed, PROBE, round, i]. An instance's plant is drawn from its seed, the noise of its
    episodes from the seed with a 0 appended."""
    prefix = [campaign_seed, which] if round is None else [campaign_seed, which, round]
    return [[*prefix, i] for i in range(n)]


def instance_thetas(system: System, campaign_seed: int, which: int, n: int, round: int | None = None) -> np.ndarray:
    """(n, n_theta) true parameters of the instances of set ``which`` (:data:`SELECTION`,
    :data:`TEST`, or round ``round``'s :data:`PROBE`), each drawn from its :func:`instance_seeds`."""
    seeds = instance_seeds(campaign_seed, which, n, round)
    return np.array([system.random_instance(np.random.default_rng(seed)) for seed in seeds])


def noise_seeds(campaign_seed: int, which: int, n: int, round: int | None = None) -> list[list[int]]:
    """The seeds of the episodes' noise on the n instances of set ``which``."""
    return [[*seed, 0] for seed in instance_seeds(campaign_seed, which, n, round)]


def nominal_noise_seeds(campaign_seed: int, which: int, n: int) -> list[list[int]]:
    """The seeds of the noise of the n nominal-plant episodes that go with set ``which``'s
    evaluations, the model's and the expert's: the test set's [campaign_seed, NOMINAL, j, 0], any
    other set's [campaign_seed, NOMINAL, which, j, 0], so that the selection never sees the test's
    nominal noise."""
    return noise_seeds(campaign_seed, NOMINAL, n, None if which == TEST else which)


@dataclass(frozen=True)
class Evaluation:
    """A policy's whole task on each instance of a set, told θ_nom and told its true θ."""

    reward_nominal: tuple[float, ...]
    """Reward per instance, told θ_nom."""
    reward_true: tuple[float, ...]
    crashed_nominal: tuple[bool, ...]
    succeeded_true: tuple[bool, ...]
    nominal_plant_reward: float
    """The task on the nominal plant, told θ_nom: the mean reward of its noisy episodes."""
    crash_s_nominal: tuple[float | None, ...] = ()
    """Per instance, the task time [s] of the crash told θ_nom; None: it stayed up."""

    def failures(self) -> list[int]:
        """The instances where the policy did worst: it crashed told θ_nom, missed the task told the
        true θ, or had the worst quarter of rewards told the true θ (the hardest plants even when
        all succeed)."""
        reward = np.asarray(self.reward_true)
        worst = np.quantile(reward, 0.25)
        return [
            i for i in range(len(reward)) if self.crashed_nominal[i] or not self.succeeded_true[i] or reward[i] <= worst
        ]

    def figures(self, seed: int = 0) -> dict[str, float]:
        """Crash-free share told θ_nom, success told the true θ, the paired adaptation gain with its
        95 % bootstrap interval (2,000 resamples of the instances), the nominal plant's reward."""
        gain = np.asarray(self.reward_true) - np.asarray(self.reward_nominal)
        rng = np.random.default_rng(seed)
        means = gain[rng.integers(0, len(gain), size=(2000, len(gain)))].mean(axis=1)
        return {
            "instances": len(gain),
            "crash_free": 1.0 - float(np.mean(self.crashed_nominal)),
            "success_true": float(np.mean(self.succeeded_true)),
            "mean_reward_nominal": float(np.mean(self.reward_nominal)),
            "mean_reward_true": float(np.mean(self.reward_true)),
            "gain": float(gain.mean()),
            "gain_low": float(np.quantile(means, 0.025)),
            "gain_high": float(np.quantile(means, 0.975)),
            "nominal_plant_reward": self.nominal_plant_reward,
        }


def _run_task(system: System, plant: Plant, policy: Policy, seed: Sequence[int] | None):
    """The system's whole task from its start, with the robot's noise drawn from ``seed`` (None:
    noise-free): its outcome, whether it succeeded, and the task time [s] it ran."""
    task = system.task()
    noise, rng = (None, None) if seed is None else (system.episode_noise, np.random.default_rng(seed))
    episode = task.run(plant, policy, task.initial_state(), task.duration_s, noise=noise, rng=rng)
    return task.outcome(episode), task.succeeded(episode), (len(episode.states) - 1) * episode.dt


def evaluate(
    card: ModelCard,
    thetas: np.ndarray,
    noise: Sequence[Sequence[int]] | None = None,
    nominal_noise: Sequence[Sequence[int]] = (),
) -> Evaluation:
    """The system's whole task, from its start, on each plant of ``thetas`` (n, n_theta), the
    policy told θ_nom and told each plant's true θ, both on the same noise (the robot's, drawn from
    ``noise[i]`` on plant i; None: noise-free), and on the nominal plant once per seed of
    ``nominal_noise`` told θ_nom (its mean reward; none: NaN)."""
    system = get_system(card.system)
    policy = AmpcPolicy(card)

    def run(theta_true: np.ndarray | None, told: np.ndarray | None, seed: Sequence[int] | None):
        plant = Plant(system, theta_true, control_dt=card.control_dt)
        return _run_task(system, plant, lambda s: policy(s, told), seed)

    seeds = noise if noise is not None else [None] * len(thetas)
    nominal = [run(None, None, seed)[0].reward for seed in nominal_noise]
    told_nom = [run(theta, None, seed) for theta, seed in zip(thetas, seeds, strict=True)]
    told_true = [run(theta, theta, seed) for theta, seed in zip(thetas, seeds, strict=True)]
    return Evaluation(
        tuple(o.reward for o, _, _ in told_nom),
        tuple(o.reward for o, _, _ in told_true),
        tuple(o.crashed for o, _, _ in told_nom),
        tuple(ok for _, ok, _ in told_true),
        float(np.mean(nominal)) if nominal else float("nan"),
        tuple(t if o.crashed else None for o, _, t in told_nom),
    )


def evaluate_set(
    card: ModelCard,
    campaign_seed: int,
    which: int,
    n: int,
    round: int | None = None,
    part: int = 0,
    parts: int = 1,
    nominal_episodes: int = 0,
) -> Evaluation:
    """A campaign's evaluation of ``card`` on part ``part`` of ``parts`` (a contiguous slice) of the
    n instances of set ``which`` (a probe's: of ``round``), with the robot's noise seeded per
    instance (:func:`noise_seeds`), and with the first part ``nominal_episodes`` noisy episodes on
    the nominal plant (:func:`nominal_noise_seeds`)."""
    thetas = np.array_split(instance_thetas(get_system(card.system), campaign_seed, which, n, round), parts)[part]
    noise = np.array_split(np.array(noise_seeds(campaign_seed, which, n, round)), parts)[part].tolist()
    nominal = nominal_noise_seeds(campaign_seed, which, nominal_episodes) if part == 0 else []
    return evaluate(card, thetas, noise, nominal)


def joined(parts: list[Evaluation]) -> Evaluation:
    """One evaluation of the instances of ``parts`` in order (each a slice of one set), with the
    first part's nominal-plant reward."""

    def chained(name: str) -> tuple:
        return tuple(v for part in parts for v in getattr(part, name))

    return Evaluation(
        chained("reward_nominal"),
        chained("reward_true"),
        chained("crashed_nominal"),
        chained("succeeded_true"),
        parts[0].nominal_plant_reward,
        chained("crash_s_nominal"),
    )


def expert_outcomes(
    system_name: str, thetas, noise: Sequence[Sequence[int]] | None = None, structured: bool = False
) -> list[tuple[float, float | None]]:
    """The expert's (the MPC's, told θ_nom) whole task on the plant of each true θ of ``thetas``
    (None: the nominal plant), with the robot's noise drawn from ``noise[i]`` (None: noise-free):
    per plant (reward, task time [s] of the crash or None). What a policy's nominal reward is
    measured against (on the noise of :func:`nominal_noise_seeds`: noise-free, the wheelbot's MPC
    warm-started at the upright rest stays there and never turns), and whether a policy's crash is
    the plant's or the imitation's (scripts/compare-models.py --expert).

    The MPC solves every OCP interval and its input is applied as it is; ``structured``: it solves
    at the system's policy rate and its input goes through the system's policy structure
    (:func:`workers.policy.in_structure`), as a robot running a perfect imitation would apply it."""
    system = get_system(system_name)
    ocp = ParametricOcp(system)
    dt = (system.policy_dt or ocp.settings.dt) if structured else ocp.settings.dt
    seeds = noise if noise is not None else [None] * len(thetas)
    out = []
    for theta, seed in zip(thetas, seeds, strict=True):
        mpc = MpcPolicy(ocp)
        policy = in_structure(mpc, system.policy_structure, system.u_min, system.u_max) if structured else mpc
        outcome, _, ran_s = _run_task(system, Plant(system, theta, control_dt=dt), policy, seed)
        out.append((outcome.reward, ran_s if outcome.crashed else None))
    return out


def target_checks(figures: dict[str, float], targets: CampaignTargets) -> dict[str, bool]:
    """Per target, whether an evaluation's ``figures`` meet it (a target set to None always is;
    the nominal margin needs the expert's reward on the same noise, ``expert_nominal_reward``)."""
    margin = targets.nominal_margin
    return {
        "crash_free": figures["crash_free"] >= targets.crash_free,
        "success_true": figures["success_true"] >= targets.success_true,
        "gain": targets.gain_above is None or figures["gain_low"] > targets.gain_above,
        "nominal": margin is None or figures["nominal_plant_reward"] >= figures["expert_nominal_reward"] - margin,
    }


def targets_met(figures: dict[str, float], targets: CampaignTargets) -> bool:
    return all(target_checks(figures, targets).values())


def selection_score(figures: dict[str, float], targets: CampaignTargets) -> float:
    """How the selection instances rank a model: the number of ``targets`` it meets there first,
    then its crash-free share and task success, then its mean reward told the true θ (in the task's
    reward units, |R| < 100; a crash costs the task's failure reward there too). The fraction
    after the count stays below 1, so a model that meets more targets always ranks first."""
    met = sum(target_checks(figures, targets).values())
    return met + (figures["crash_free"] + figures["success_true"]) / 2.5 + 1e-3 * figures["mean_reward_true"]


class CampaignSpec(Settings):
    """A campaign: the system, its seed, and the targets, budget and recipe it runs with (targets
    and recipe left unset: the system's, :attr:`System.campaign_targets`, :attr:`System.campaign_recipe`)."""

    system: str
    """A registered system."""
    seed: JsonInt = Field(0, ge=0, le=INT32_MAX)
    """Seed of the synthesis jobs, and of the selection and test instances."""
    targets: CampaignTargets | None = None
    """When the policy is worth tuning; None: the system's."""
    budget: CampaignBudget = CampaignBudget()
    """What the campaign may spend."""
    recipe: CampaignRecipe | None = None
    """How each round labels and trains; None: the system's."""

    def for_system(self) -> CampaignSpec:
        """The spec with the system's targets and recipe where it leaves them unset."""
        system = get_system(self.system)
        return self.model_copy(
            update={"targets": self.targets or system.campaign_targets, "recipe": self.recipe or system.campaign_recipe}
        )
