"""A simulated robot: one plant instance that runs its system's episodes of π(s, θ) and scores
them with the system's task (see :mod:`workers.tasks`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workers.episode import Plant
from workers.policy import AmpcPolicy
from workers.systems import get_system


@dataclass(frozen=True)
class EpisodeResult:
    reward: float
    crashed: bool
    reason: str | None = None


class SimulatedRobot:
    """A robot of the model's system whose true parameters are drawn in the paper's bounds from
    ``instance_seed`` (None: the nominal plant). Every episode is the system's task
    (:meth:`System.task`) at the model's rate; ``duration_s`` overrides the task's length."""

    def __init__(self, policy: AmpcPolicy, instance_seed: int | None = None, duration_s: float | None = None) -> None:
        system = get_system(policy.card.system)
        theta_true = (
            system.theta_nominal
            if instance_seed is None
            else system.random_instance(np.random.default_rng(instance_seed))
        )
        self.plant = Plant(system, theta_true, control_dt=policy.card.control_dt)
        self.policy = policy
        self.task = system.task()
        self.duration_s = duration_s or self.task.duration_s

    @property
    def theta_true(self) -> np.ndarray:
        return self.plant.theta

    def run(self, theta: dict[str, float] | np.ndarray) -> EpisodeResult:
        ep = self.task.run(self.plant, lambda s: self.policy(s, theta), duration_s=self.duration_s)
        out = self.task.outcome(ep)
        return EpisodeResult(out.reward, out.crashed, out.reason)
