"""Closed-loop validation of a trained AMPC on the plant simulator, stored with the model.

(a) the nominal plant, from the task's start and from random states; (b) K random plant
instances (θ_true uniform in the paper's bounds) with the policy at θ_nom; (c) the same
instances with the policy at each instance's θ_true. (c) beating (b) is the evidence that the
sensitivity network adapts the policy. The episodes are the system's task (:mod:`workers.tasks`).

The instances are the first K of the *test* set (:data:`workers.campaign.TEST`, campaign seed 0),
whatever the training's seed: no choice is ever made on them, so the figures a card shows are
honest. A choice among trainings (``paampc train --seeds``) is made on the *selection* set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workers.campaign import TEST, instance_thetas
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


def _episodes(task: EpisodeTask, policy: AmpcPolicy, plant: Plant, theta, starts, duration: float) -> list[dict]:
    out = []
    for x0 in starts:
        ep = task.run(plant, lambda s: policy(s, theta), x0, duration)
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
    a_start = _episodes(task, policy, nominal, None, start, duration)
    a_random = _episodes(task, policy, nominal, None, random_starts, duration)
    instances = list(instance_thetas(system, 0, TEST, st.instances))
    b, c = [], []
    for theta_true in instances:
        plant = Plant(system, theta_true, control_dt=dt)
        b += _episodes(task, policy, plant, None, start, duration)
        c += _episodes(task, policy, plant, plant.theta, start, duration)
    report = {
        "settings": {**st.__dict__, "duration_s": duration},
        "instance_set": "test",
        f"nominal_{task.start_label}": _summary(a_start),
        "nominal_random_states": _summary(a_random) if a_random else None,
    }
    if instances:
        report |= {
            "instances_theta_nominal": _summary(b),
            "instances_theta_true": _summary(c),
            "adaptation_gain": _summary(c)["mean_reward"] - _summary(b)["mean_reward"],
        }
    return report
