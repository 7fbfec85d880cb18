"""A simulated robot: one plant instance that runs 20 s episodes of π(s, θ) and scores them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workers.episode import Plant, run_episode
from workers.policy import AmpcPolicy
from workers.systems import get_system
from workers.systems.cartpole import episode_reward

HANGING = np.array([0.0, np.pi, 0.0, 0.0])


@dataclass(frozen=True)
class EpisodeResult:
    reward: float
    crashed: bool
    reason: str | None = None


class SimulatedRobot:
    """A cartpole whose true parameters are drawn in the paper's bounds from ``instance_seed``
    (None: the nominal plant). Every episode starts hanging and lasts 20 s at the model's rate."""

    def __init__(self, policy: AmpcPolicy, instance_seed: int | None = None, duration_s: float = 20.0) -> None:
        system = get_system(policy.description["system"])
        theta_true = (
            system.theta_nominal
            if instance_seed is None
            else system.random_instance(np.random.default_rng(instance_seed))
        )
        self.plant = Plant(system, theta_true, control_dt=policy.description["control_dt"])
        self.policy = policy
        self.duration_s = duration_s

    @property
    def theta_true(self) -> np.ndarray:
        return self.plant.theta

    def run(self, theta: dict[str, float] | np.ndarray) -> EpisodeResult:
        ep = run_episode(self.plant, lambda s: self.policy(s, theta), HANGING, self.duration_s)
        if ep.diverged:
            return EpisodeResult(0.0, True, "the simulation diverged")
        return EpisodeResult(episode_reward(ep.states), False)
