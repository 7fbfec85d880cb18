"""Episode tasks: what one fine-tuning episode of a system is (start, length, setpoints, stop
condition, reward, success), so that the simulated robot and the closed-loop validation work
for every system without knowing which one it is. Each system returns its own from
:meth:`workers.systems.System.task`."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from workers.episode import Episode, EpisodeNoise, Policy, SampledPlant, run_episode


@dataclass(frozen=True)
class EpisodeOutcome:
    """How an episode is reported to a tuning study."""

    reward: float
    crashed: bool
    """The episode failed outright (a crash or a diverged simulation)."""
    reason: str | None = None


class EpisodeTask(ABC):
    """One system's fine-tuning episode."""

    duration_s: float
    """Episode length T [s]."""
    start_label: str
    """Name of the task's initial state in validation reports (``nominal_<label>``)."""

    @abstractmethod
    def initial_state(self) -> np.ndarray:
        """The state every episode starts from: (nx,)."""

    def reference(self) -> Callable[[float], np.ndarray] | None:
        """Setpoint schedule t → (nx,) subtracted from the state before the policy; None: none."""
        return None

    def setpoint_changes(self) -> tuple[float, ...]:
        """Times [s] at which the setpoint schedule steps (where the task is hardest); none: ()."""
        return ()

    def stop(self) -> Callable[[np.ndarray], bool] | None:
        """Condition that ends an episode early (a crash); None: none."""
        return None

    @abstractmethod
    def outcome(self, episode: Episode) -> EpisodeOutcome:
        """The reward (and crash) of a finished episode."""

    @abstractmethod
    def succeeded(self, episode: Episode) -> bool:
        """Whether the episode did what the task asks (validation's success rate)."""

    def metrics(self, episode: Episode) -> dict[str, float]:
        """Task-specific figures of one episode, averaged in validation reports."""
        return {}

    def run(
        self,
        plant: SampledPlant,
        policy: Policy,
        x0: np.ndarray | None = None,
        duration_s: float | None = None,
        noise: EpisodeNoise | None = None,
        rng: np.random.Generator | None = None,
        start_s: float = 0.0,
    ) -> Episode:
        """One episode of ``policy`` on ``plant`` (default start and length: the task's).

        noise (drawn from ``rng``): the start spread uniformly around x0, measurement and input
        noise along the run (see :func:`workers.episode.run_episode`); None: deterministic.
        start_s [s]: the episode begins at that time of the task, at x0 relative to the setpoint
        then, and follows the setpoints from there (a piece of the task, e.g. one turn)."""
        start = self.initial_state() if x0 is None else np.asarray(x0, dtype=float)
        reference = self.reference()
        if start_s and reference is not None:
            whole = reference
            start = start + whole(start_s)
            reference = lambda t: whole(start_s + t)  # noqa: E731
        if noise is not None and noise.initial_spread:
            if rng is None:
                raise ValueError("a noisy episode needs its rng")
            spread = np.asarray(noise.initial_spread, dtype=float)
            start = start + rng.uniform(-spread, spread)
        return run_episode(plant, policy, start, duration_s or self.duration_s, reference, self.stop(), noise, rng)
