"""A simulated robot: one plant instance that runs its system's episodes of π(s, θ) and scores
them with the system's task (see :mod:`workers.tasks`)."""

from __future__ import annotations

import numpy as np

from workers.plant import Plant
from workers.policy import AmpcPolicy
from workers.systems import get_system
from workers.tasks import EpisodeOutcome


class SimulatedRobot:
    """A robot of the model's system whose true parameters are drawn in the paper's bounds from
    ``instance_seed`` (None: the nominal plant). Every episode is the system's task
    (:meth:`System.task`) at the model's rate; ``duration_s`` overrides the task's length.

    Episodes carry the system's randomness (:attr:`System.episode_noise`: start spread,
    measurement and input noise), each episode seeded on its own so that a study is repeatable;
    ``noisy=False`` runs them deterministically (tests, the noise-free reference)."""

    def __init__(
        self,
        policy: AmpcPolicy,
        instance_seed: int | None = None,
        duration_s: float | None = None,
        noisy: bool = True,
        noise_seed: int | None = None,
    ) -> None:
        system = get_system(policy.card.system)
        self.noise = system.episode_noise if noisy else None
        self.noise_seed = (instance_seed or 0) if noise_seed is None else noise_seed
        """Seed of the episodes' noise where :meth:`run` is given none (default: the instance seed)."""
        self.episodes = 0
        """Episodes run so far."""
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

    def run(self, theta: dict[str, float] | np.ndarray, seed: int | None = None) -> EpisodeOutcome:
        """One episode at θ. seed: its noise; None: the robot's next, from (noise_seed, episodes so far)."""
        rng = np.random.default_rng([self.noise_seed, self.episodes] if seed is None else seed)
        self.episodes += 1
        ep = self.task.run(
            self.plant, lambda s: self.policy(s, theta), duration_s=self.duration_s, noise=self.noise, rng=rng
        )
        return self.task.outcome(ep)
