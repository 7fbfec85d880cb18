"""Closed-loop validation of a trained AMPC on the plant simulator, stored with the model.

(a) the nominal plant, from the task's start and from random states; (b) K random plant
instances (θ_true uniform in the paper's bounds) with the policy at θ_nom; (c) the same
instances with the policy at each instance's θ_true. (c) beating (b) is the evidence that the
sensitivity network adapts the policy. The episodes are the system's task (:mod:`workers.tasks`).

The instances are the first K of the *test* set (:data:`workers.campaign.TEST`, campaign seed 0),
whatever the training's seed: no choice is ever made on them, so the figures a card shows are
honest. A choice among trainings (``paampc train --seeds``) is made on the *selection* set.

Every episode carries the robot's noise (:attr:`System.episode_noise`: start spread, measurement
and input noise), seeded as a campaign's test evaluation seeds it: instance i's on
:func:`workers.campaign.noise_seeds` (the same for (b) and (c), so the gain is paired on the noise
too), the nominal plant's j-th on :func:`workers.campaign.nominal_noise_seeds`. A card validated
before the noise has no ``noise`` in its settings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workers.campaign import TEST, Evaluation, instance_thetas, noise_seeds, nominal_noise_seeds
from workers.model_card import ModelCard
from workers.plant import Plant
from workers.policy import AmpcPolicy
from workers.systems import get_system
from workers.tasks import EpisodeTask


@dataclass(frozen=True)
class ValidationSettings:
    """Size of the closed-loop validation (a training's: :meth:`TrainingSettings.validation`)."""

    instances: int
    """K random plant instances for (b) and (c)."""
    random_states: int
    """Random initial states (besides the task's start) on the nominal plant."""
    duration_s: float | None = None
    """Episode length; None: the task's (the paper's T)."""
    seed: int = 0
    """Seed of the random initial states (the instances are the test set's, see the module)."""


def _episodes(
    task: EpisodeTask, policy: AmpcPolicy, plant: Plant, theta, starts, duration: float, noise, seeds
) -> list[dict]:
    """One episode from each start, told ``theta`` (None: θ_nom), its noise drawn from its seed."""
    out = []
    for x0, seed in zip(starts, seeds, strict=True):
        ep = task.run(plant, lambda s: policy(s, theta), x0, duration, noise, np.random.default_rng(seed))
        outcome = task.outcome(ep)
        out.append({"ok": task.succeeded(ep), "reward": outcome.reward, "crashed": outcome.crashed, **task.metrics(ep)})
    return out


def _summary(results: list[dict]) -> dict:
    rew = [r["reward"] for r in results]
    summary = {
        "episodes": len(results),
        "success_rate": float(np.mean([r["ok"] for r in results])),
        "mean_reward": float(np.mean(rew)),
        "min_reward": float(np.min(rew)),
        "crash_rate": float(np.mean([r["crashed"] for r in results])),
    }
    for key in sorted(set(results[0]) - {"ok", "reward", "crashed"}):
        values = np.array([r[key] for r in results], dtype=float)
        finite = values[np.isfinite(values)]
        summary[f"mean_{key}"] = float(np.mean(finite)) if finite.size else None
    return summary


def validate_closed_loop(card: ModelCard, st: ValidationSettings) -> dict:
    """The (a)–(c) figures of a model card."""
    system = get_system(card.system)
    task = system.task()
    duration = st.duration_s or task.duration_s
    policy = AmpcPolicy(card)
    dt = card.control_dt
    rng = np.random.default_rng(st.seed)
    random_starts = [system.default_region.sample(rng) for _ in range(st.random_states)]
    start = [task.initial_state()]
    nominal = Plant(system, control_dt=dt)
    noise = system.episode_noise
    nominal_seeds = nominal_noise_seeds(0, TEST, 1 + len(random_starts))
    a_start = _episodes(task, policy, nominal, None, start, duration, noise, nominal_seeds[:1])
    a_random = _episodes(task, policy, nominal, None, random_starts, duration, noise, nominal_seeds[1:])
    instances = list(instance_thetas(system, 0, TEST, st.instances))
    b, c = [], []
    for theta_true, seed in zip(instances, noise_seeds(0, TEST, st.instances), strict=True):
        plant = Plant(system, theta_true, control_dt=dt)
        b += _episodes(task, policy, plant, None, start, duration, noise, [seed])
        c += _episodes(task, policy, plant, plant.theta, start, duration, noise, [seed])
    report = {
        "settings": {**st.__dict__, "duration_s": duration, "noise": True},
        "instance_set": "test",
        f"nominal_{task.start_label}": _summary(a_start),
        "nominal_random_states": _summary(a_random) if a_random else None,
    }
    if instances:
        paired = Evaluation(
            tuple(r["reward"] for r in b),
            tuple(r["reward"] for r in c),
            tuple(r["crashed"] for r in b),
            tuple(r["ok"] for r in c),
            a_start[0]["reward"],
        ).figures()
        report |= {
            "instances_theta_nominal": _summary(b),
            "instances_theta_true": _summary(c),
            "adaptation_gain": paired["gain"],
            "adaptation_gain_interval": [paired["gain_low"], paired["gain_high"]],
        }
    return report
