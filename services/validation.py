"""Closed-loop validation of a trained AMPC on the plant simulator, stored with the model.

(a) the nominal plant; (b) K random plant instances (θ_true uniform in the paper's bounds) with
the policy at θ_nom; (c) the same instances with the policy at each instance's θ_true. (c)
beating (b) is the evidence that the sensitivity network adapts the policy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workers.episode import Plant, run_episode
from workers.policy import AmpcPolicy
from workers.systems import get_system
from workers.systems.cartpole import EPISODE_TRACK_LIMIT, UPRIGHT_BAND, episode_reward, wrap_angle

HANGING = np.array([0.0, np.pi, 0.0, 0.0])


@dataclass(frozen=True)
class ValidationSettings:
    """Size of the closed-loop validation."""

    instances: int = 20
    """K random plant instances for (b) and (c)."""
    random_states: int = 10
    """Random initial states (besides hanging) on the nominal plant."""
    duration_s: float = 20.0
    """Episode length (the paper's T)."""
    hold_s: float = 5.0
    """A swing-up succeeds when the pole is within ±15° for at least the last ``hold_s``."""
    seed: int = 0


def swing_up_succeeded(states: np.ndarray, dt: float, hold_s: float) -> bool:
    """Upright (±15°) over the last ``hold_s`` seconds and never beyond the track limit."""
    k = max(1, round(hold_s / dt))
    upright = np.abs(wrap_angle(states[-k:, 1])) <= UPRIGHT_BAND
    return bool(np.all(upright) and np.all(np.abs(states[:, 0]) <= EPISODE_TRACK_LIMIT))


def _episodes(policy: AmpcPolicy, plant: Plant, theta, starts, st: ValidationSettings) -> list[tuple[bool, float]]:
    out = []
    for x0 in starts:
        ep = run_episode(plant, lambda s: policy(s, theta), x0, st.duration_s)
        ok = not ep.diverged and swing_up_succeeded(ep.states, ep.dt, st.hold_s)
        out.append((ok, episode_reward(ep.states) if not ep.diverged else 0.0))
    return out


def _summary(results: list[tuple[bool, float]]) -> dict:
    succ = [r[0] for r in results]
    rew = [r[1] for r in results]
    return {
        "episodes": len(results),
        "success_rate": float(np.mean(succ)),
        "mean_reward": float(np.mean(rew)),
        "min_reward": float(np.min(rew)),
    }


def validate_closed_loop(description: dict, settings: ValidationSettings | None = None) -> dict:
    """The (a)–(c) figures of a model description."""
    st = settings or ValidationSettings()
    system = get_system(description["system"])
    policy = AmpcPolicy(description)
    dt = float(description["control_dt"])
    rng = np.random.default_rng(st.seed)
    random_starts = [system.default_region.sample(rng) for _ in range(st.random_states)]
    nominal = Plant(system, control_dt=dt)
    a_hanging = _episodes(policy, nominal, None, [HANGING], st)
    a_random = _episodes(policy, nominal, None, random_starts, st)
    instances = [system.random_instance(rng) for _ in range(st.instances)]
    b, c = [], []
    for theta_true in instances:
        plant = Plant(system, theta_true, control_dt=dt)
        b += _episodes(policy, plant, None, [HANGING], st)
        c += _episodes(policy, plant, plant.theta, [HANGING], st)
    return {
        "settings": st.__dict__,
        "nominal_hanging": _summary(a_hanging),
        "nominal_random_states": _summary(a_random),
        "instances_theta_nominal": _summary(b),
        "instances_theta_true": _summary(c),
        "adaptation_gain": _summary(c)["mean_reward"] - _summary(b)["mean_reward"],
    }
