"""One closed-loop episode: a policy on a plant from a start for a while, with the robot's
randomness where asked, and the record it leaves. Nothing here knows which system the plant
simulates (:class:`workers.plant.Plant` does), so the systems' tasks can build on it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

Policy = Callable[[np.ndarray], np.ndarray]
"""state (nx,) → input (nu,)."""


class SampledPlant(Protocol):
    """A plant as the closed loop sees it: each input clipped to its bounds and held for one
    control interval (zero-order hold), the state read at the control instants."""

    @property
    def control_dt(self) -> float:
        """Control interval [s]."""

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(u_min, u_max): (nu,) each."""

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The state one control interval after x under u (non-finite: the simulation diverged)."""


@dataclass(frozen=True)
class EpisodeNoise:
    """A robot's randomness in one episode, which a simulated robot reproduces (seeded per
    episode): the start is never exactly the task's, the policy sees a measured state, and the
    actuator does not apply exactly the commanded input. Empty tuples: no noise of that kind."""

    initial_spread: tuple[float, ...] = ()
    """Half-widths of a uniform spread of the initial state around the task's start, one per state."""
    measurement_std: tuple[float, ...] = ()
    """Standard deviations of Gaussian noise on the state the policy sees, one per state (the
    plant moves on from the true state)."""
    input_std: tuple[float, ...] = ()
    """Standard deviations of Gaussian noise on the applied input, one per input, added to the
    command before it is clipped to the input bounds (the actuator's own limit)."""

    def check(self, nx: int, nu: int) -> list[str]:
        """What is wrong with the sizes and signs for a system of nx states and nu inputs."""
        problems = []
        for name, values, n in (
            ("initial_spread", self.initial_spread, nx),
            ("measurement_std", self.measurement_std, nx),
            ("input_std", self.input_std, nu),
        ):
            if values and len(values) != n:
                problems.append(f"episode_noise.{name} needs {n} values or none")
            if any(not v >= 0 for v in values):
                problems.append(f"episode_noise.{name} must be non-negative")
        return problems


@dataclass
class Episode:
    """One closed-loop run: states (K+1, nx) at the control instants, inputs (K, nu)."""

    states: np.ndarray
    inputs: np.ndarray
    dt: float
    diverged: bool
    """The state became non-finite or absurdly large and the run was stopped."""
    references: np.ndarray | None = None
    """(K+1, nx) setpoints at the control instants (the policy saw states − references), or
    None for a run without setpoints."""
    stopped: bool = False
    """The run's stop condition (a crash) held at the last state and ended it early."""


def run_episode(
    plant: SampledPlant,
    policy: Policy,
    x0: np.ndarray,
    duration: float,
    reference: Callable[[float], np.ndarray] | None = None,
    stop: Callable[[np.ndarray], bool] | None = None,
    noise: EpisodeNoise | None = None,
    rng: np.random.Generator | None = None,
) -> Episode:
    """Run ``policy`` on ``plant`` from x0 for ``duration`` seconds, inputs clipped to bounds.

    reference(t) → (nx,) setpoint at time t [s]: the policy is given x − reference(t), the
    error state (a system's cyclic coordinates, shifted). stop(x) → True ends the run there.
    noise: measurement noise on the state the policy is given and input noise on what the plant
    gets, drawn from ``rng`` (required with it); stop and the recorded states stay the true ones.
    The recorded inputs are the applied (noisy, clipped) ones.
    """
    n_steps = round(duration / plant.control_dt)
    lo, hi = plant.input_bounds
    meas_std = np.asarray(noise.measurement_std if noise else (), dtype=float)
    input_std = np.asarray(noise.input_std if noise else (), dtype=float)
    if (meas_std.size or input_std.size) and rng is None:
        raise ValueError("a noisy episode needs its rng")
    xs = [np.asarray(x0, dtype=float)]
    refs = [] if reference is None else [np.asarray(reference(0.0), dtype=float)]
    us = []

    def finish(diverged: bool, stopped: bool = False) -> Episode:
        ref_arr = np.array(refs) if reference is not None else None
        return Episode(np.array(xs), np.array(us), plant.control_dt, diverged, ref_arr, stopped)

    for k in range(n_steps):
        if stop is not None and stop(xs[-1]):
            return finish(False, True)
        measured = xs[-1] + rng.normal(0.0, meas_std) if meas_std.size else xs[-1]  # type: ignore[union-attr]
        seen = measured if reference is None else measured - refs[-1]
        u = np.asarray(policy(seen), dtype=float).ravel()
        if input_std.size:
            u = u + rng.normal(0.0, input_std)  # type: ignore[union-attr]
        u = np.clip(u, lo, hi)
        x_next = plant.step(xs[-1], u)
        us.append(u)
        xs.append(x_next)
        if reference is not None:
            refs.append(np.asarray(reference((k + 1) * plant.control_dt), dtype=float))
        if not np.all(np.isfinite(x_next)) or np.max(np.abs(x_next)) > 1e6:
            return finish(True)
    return finish(False, stop is not None and stop(xs[-1]))
