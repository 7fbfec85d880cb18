"""Episode tasks: what one fine-tuning episode of a system is (start, length, setpoints, stop
condition, reward, success), so that the simulated robot and the closed-loop validation work
for every system without knowing which one it is."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from workers.episode import Episode, Plant, Policy, run_episode
from workers.errors import UnknownSystemError
from workers.systems import cartpole, wheelbot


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
        self, plant: Plant, policy: Policy, x0: np.ndarray | None = None, duration_s: float | None = None
    ) -> Episode:
        """One episode of ``policy`` on ``plant`` (default start and length: the task's)."""
        start = self.initial_state() if x0 is None else np.asarray(x0, dtype=float)
        return run_episode(plant, policy, start, duration_s or self.duration_s, self.reference(), self.stop())


class CartpoleSwingUp(EpisodeTask):
    """The cartpole's episode: 20 s from hanging at rest; the paper's R_cartpole."""

    duration_s = 20.0
    start_label = "hanging"

    def __init__(self, hold_s: float = 5.0) -> None:
        self.hold_s = hold_s
        """A swing-up succeeds when the pole is within ±15° for at least the last ``hold_s``."""

    def initial_state(self) -> np.ndarray:
        return np.array([0.0, np.pi, 0.0, 0.0])

    def outcome(self, episode: Episode) -> EpisodeOutcome:
        if episode.diverged:
            return EpisodeOutcome(0.0, True, "the simulation diverged")
        return EpisodeOutcome(cartpole.episode_reward(episode.states), False)

    def succeeded(self, episode: Episode) -> bool:
        """Upright (±15°) over the last ``hold_s`` seconds and never beyond the track limit."""
        if episode.diverged:
            return False
        k = max(1, round(self.hold_s / episode.dt))
        upright = np.abs(cartpole.wrap_angle(episode.states[-k:, 1])) <= cartpole.UPRIGHT_BAND
        return bool(np.all(upright) and np.all(np.abs(episode.states[:, 0]) <= cartpole.EPISODE_TRACK_LIMIT))


class WheelbotYawSteps(EpisodeTask):
    """The wheelbot's episode: 22 s balancing in place from upright at rest through the four
    90° yaw steps of the robot's BO experiment; the paper's reward, −1 on a crash."""

    duration_s = wheelbot.EPISODE_DURATION
    start_label = "upright"
    success_yaw_error = 0.1
    """An episode succeeds without a crash and with a settled yaw error below this [rad]."""

    def initial_state(self) -> np.ndarray:
        return np.zeros(10)

    def reference(self) -> Callable[[float], np.ndarray]:
        return wheelbot.reference_state

    def stop(self) -> Callable[[np.ndarray], bool]:
        return lambda x: bool(np.any(np.abs(x[1:3]) > wheelbot.CRASH_ANGLE))

    def outcome(self, episode: Episode) -> EpisodeOutcome:
        if episode.diverged:
            return EpisodeOutcome(-1.0, True, "the simulation diverged")
        if wheelbot.crashed(episode.states):
            return EpisodeOutcome(-1.0, True, f"crashed: |roll| or |pitch| > {wheelbot.CRASH_ANGLE} rad")
        return EpisodeOutcome(wheelbot.episode_reward(episode.states, episode.references), False)

    def succeeded(self, episode: Episode) -> bool:
        if episode.diverged or wheelbot.crashed(episode.states):
            return False
        return self.metrics(episode)["settled_yaw_error"] < self.success_yaw_error

    def metrics(self, episode: Episode) -> dict[str, float]:
        """settled_yaw_error [rad] (see :func:`wheelbot.settled_yaw_error`), NaN after a crash;
        upright_s: time until the crash (the whole episode without one) [s]."""
        upright = (len(episode.states) - 1) * episode.dt
        if episode.diverged or wheelbot.crashed(episode.states):
            return {"settled_yaw_error": float("nan"), "upright_s": upright}
        return {
            "settled_yaw_error": wheelbot.settled_yaw_error(episode.states, episode.references, episode.dt),
            "upright_s": upright,
        }


_TASKS: dict[str, type[EpisodeTask]] = {"cartpole": CartpoleSwingUp, "wheelbot": WheelbotYawSteps}


def task_for(system_name: str) -> EpisodeTask:
    """The episode task of a registered system."""
    try:
        return _TASKS[system_name]()
    except KeyError:
        raise UnknownSystemError(system_name, sorted(_TASKS)) from None
