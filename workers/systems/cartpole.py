"""The cartpole of the paper: a cart on a 0.78 m track driven by a DC motor, a free pole.

State s = [x, θ, v, ω] (m, rad, m/s, rad/s; θ = 0 upright, ±π hanging); input u: motor
voltage [V], |u| ≤ 9. MPC parameters θ = [m_add, M, C1, C2, C3] in the paper's order.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

from workers.systems import (
    BenchmarkSizes,
    CampaignRecipe,
    CampaignTargets,
    Episode,
    EpisodeNoise,
    EpisodeOutcome,
    EpisodeTask,
    NetworkDefaults,
    NetworkSettings,
    OcpSettings,
    Parameter,
    SamplingRegion,
    SoftStateLimit,
    StudyDefaults,
    System,
)

G = 9.81
"""Gravitational acceleration [m/s²]."""
M_ROD = 0.23
"""Mass of the rod [kg]."""
L_ROD = 0.6393037858519218
"""Length of the rod [m]."""

TRACK_LIMIT = 0.35
"""Soft track limit of the OCP, |x| ≤ 0.35 m."""
EPISODE_TRACK_LIMIT = 0.39
"""s̄_pos of the paper's reward: beyond it an episode is a failure [m]."""
UPRIGHT_BAND = np.deg2rad(15.0)
"""The pole counts as upright within ±15° [rad]."""

PARAMETERS = (
    Parameter("m_add", "kg", 0.0, 0.016, "mass added at the tip of the rod", physical_min=-M_ROD * 0.5),
    Parameter("M", "kg", 0.7213426947227305, 0.4, "cart mass plus motor equivalent mass", physical_min=0.05),
    Parameter(
        "C1",
        "N s/m",
        -7.92204723902305,
        2.0,
        "velocity coefficient of the cart force (back-EMF and friction)",
        physical_max=0.0,
    ),
    Parameter("C2", "N/V", 1.3002429170001302, 0.4, "motor constant: cart force per volt", physical_min=0.05),
    Parameter("C3", "N m s/rad", 0.0002073799633807001, 0.008, "rotary joint friction of the pole", physical_min=0.0),
)


class Cartpole(System):
    """Swing-up and stabilisation of the cartpole; the paper's first system."""

    name = "cartpole"
    state_names = ("x", "theta", "v", "omega")
    state_units = ("m", "rad", "m/s", "rad/s")
    input_names = ("u",)
    input_units = ("V",)
    parameters = PARAMETERS
    u_min = (-9.0,)
    u_max = (9.0,)
    soft_limits = (SoftStateLimit(state_index=0, limit=TRACK_LIMIT),)
    default_region = SamplingRegion(lower=(-0.35, -np.pi, -1.2, -10.0), upper=(0.35, np.pi, 1.2, 10.0))
    # max_iter 80: a start that needs more is almost always heading for a poor optimum (bench/synthesis.py)
    ocp_settings = OcpSettings(dt=0.1, horizon=40, substeps=1, starts=3, max_iter=80)
    angle_states = (1,)
    # the predecessor used 4 x 50 (Ũ) and 7 x 50 (G̃) tanh layers; these train faster and as well
    networks = NetworkDefaults(
        action=NetworkSettings((64, 64, 64, 64)), sensitivity=NetworkSettings((64,) * 6, lr=2e-3)
    )
    # paper: L_init = 0.4; a crash scores like a failed swing-up (reward 0)
    study = StudyDefaults(length_init=0.4, failure_tolerance=None, failure_reward=0.0)
    # A lab cartpole's randomness (values are our estimates, not the paper's): the cart is put
    # back at the track centre by hand (±2 cm) with the pole hanging nearly still (±3°, small
    # rates); 4096-count encoders give 1.5 mrad and 0.1 mm, velocities are filtered differences
    # (std 0.01 m/s, 0.03 rad/s at 10 Hz); the PWM amplifier and the motor's cogging put about
    # 0.2 V of noise on the commanded voltage.
    episode_noise = EpisodeNoise(
        initial_spread=(0.02, 0.05, 0.02, 0.05),
        measurement_std=(1e-4, 1.5e-3, 0.01, 0.03),
        input_std=(0.2,),
    )
    # issue 23's targets: the swing-up succeeds told the true θ on 90 of 100 plants, and adapts
    campaign_targets = CampaignTargets(crash_free=0.0, success_true=0.9, gain_above=0.0)
    # The swing-up needs states off the task's own path: along the expert's task runs alone four
    # rounds reached 23 % success told the true θ (issue 23's first cut). The shipped model's mix,
    # uniform states and the expert's runs from random states, then DAgger from both.
    campaign_recipe = CampaignRecipe(
        first_samples={"uniform": 4000, "closed_loop": 4000},
        round_samples={"policy": 1000, "task": 1000},
        epochs=1500,
    )
    benchmark = BenchmarkSizes(
        samples=80,
        fd_samples=60,
        shard_size=10,
        split_samples=10,
        target_rate=10_000,
        reference="predecessor's ~10/core-hour",
        reference_rate=10.0,
    )

    # Cost weights: a periodic angle term so that a swing-up to θ = ±2π costs the same as to 0.
    w_angle = 10.0
    w_x = 10.0
    w_v = 0.1
    w_omega = 0.05
    w_u = 0.01
    terminal_factor = 10.0

    def task(self) -> CartpoleSwingUp:
        return CartpoleSwingUp()

    def dynamics(self, x: ca.SX, u: ca.SX, theta: ca.SX) -> ca.SX:
        _pos, ang, vel, omg = x[0], x[1], x[2], x[3]
        m_add, cart_m, c1, c2, c3 = theta[0], theta[1], theta[2], theta[3], theta[4]
        m = m_add + M_ROD
        length = (L_ROD / 2 * M_ROD + L_ROD * m_add) / m
        inertia = M_ROD * L_ROD**2 / 12 + m_add * L_ROD**2
        h1 = cart_m + m
        h2 = m * length
        h4 = m * length**2 + inertia
        h7 = m * length * G
        force = c1 * vel + c2 * u[0]
        s, c = ca.sin(ang), ca.cos(ang)
        den = h2**2 * c**2 - h1 * h4
        v_dot = (h2 * h4 * omg**2 * s - h2 * h7 * c * s + h4 * force - h2 * c * c3 * omg) / (-den)
        w_dot = (h2**2 * omg**2 * c * s - h1 * h7 * s + h2 * c * force + h1 * c3 * omg) / den
        return ca.vertcat(vel, omg, v_dot, w_dot)

    def _state_cost(self, x: ca.SX) -> ca.SX:
        return (
            self.w_angle * 2 * (1 - ca.cos(x[1]))
            + self.w_x * x[0] ** 2
            + self.w_v * x[2] ** 2
            + self.w_omega * x[3] ** 2
        )

    def stage_cost(self, x: ca.SX, u: ca.SX) -> ca.SX:
        return self.ocp_settings.dt * (self._state_cost(x) + self.w_u * u[0] ** 2)

    def terminal_cost(self, x: ca.SX) -> ca.SX:
        return self.terminal_factor * self._state_cost(x)

    def initial_guesses(
        self,
        x0: np.ndarray,
        rng: np.random.Generator,
        count: int,
        step: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """Starts for the swing-up, by family: the two directions around, then energy pumping.

        The swing-up has several local optima (direction of the swing, number of swings), and a
        rollout of zero input seeds the falling trajectory, from which IPOPT finds poor ones or
        none. So: (1) states moving straight to the nearest upright (θ → 0) in 1–2.5 s,
        (2) the same the other way round (θ → ±2π), (3) a rollout of an energy-pumping
        swing-up controller, which is dynamically feasible and converges from any state;
        further starts are family (1)/(2) with a seeded random reach time and input noise.
        """
        st = self.ocp_settings
        n = st.horizon
        theta0 = float(x0[1])
        other = 2 * np.pi * (1.0 if theta0 >= 0 else -1.0)

        def towards(target: float, reach: int) -> np.ndarray:
            frac = np.clip(np.arange(n + 1) / reach, 0.0, 1.0)
            xs = np.zeros((n + 1, self.nx))
            xs[:, 0] = x0[0] * (1 - frac)
            xs[:, 1] = theta0 + (target - theta0) * frac
            xs[:, 2] = np.gradient(xs[:, 0], st.dt)
            xs[:, 3] = np.gradient(xs[:, 1], st.dt)
            xs[0] = x0
            return xs

        # a hanging pole needs about 2.5 times as long as a nearly upright one to get there
        reach = max(2, round((1.0 + 0.75 * (1.0 - np.cos(theta0))) / st.dt))
        guesses: list[tuple[np.ndarray, np.ndarray | None]] = [
            (np.zeros((n, 1)), towards(0.0, reach)),
            (np.zeros((n, 1)), towards(other, reach)),
            self._energy_pump_rollout(x0, step),
        ]
        k = 0
        while len(guesses) < count:
            target = (0.0, other)[k % 2]
            r = int(rng.integers(max(2, reach // 2), 2 * reach + 1))
            guesses.append((rng.uniform(-3.0, 3.0, size=(n, 1)), towards(target, r)))
            k += 1
        return guesses[:count]

    def _energy_pump_rollout(
        self, x0: np.ndarray, step: Callable[[np.ndarray, np.ndarray], np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Inputs and states of an energy-pumping swing-up with a PD catch near upright, rolled
        out on the OCP's model: a feasible trajectory that ends near the upright set."""
        m, length = M_ROD, L_ROD / 2
        h4 = m * length**2 + M_ROD * L_ROD**2 / 12
        h7 = m * length * G
        xs, us = [np.asarray(x0, dtype=float)], []
        for _ in range(self.ocp_settings.horizon):
            x = xs[-1]
            energy = 0.5 * h4 * x[3] ** 2 + h7 * np.cos(x[1])
            if np.cos(x[1]) > 0.9 and energy > 0.9 * h7:
                u = -(40 * np.sin(x[1]) + 6 * x[3]) + 8 * x[0] + 4 * x[2]
            else:
                u = -36.0 * np.sign(x[3] * np.cos(x[1])) * (h7 - energy) / h7 - 10 * x[0]
            u = float(np.clip(u, self.u_min[0], self.u_max[0]))
            us.append([u])
            xs.append(np.asarray(step(x, np.array([u]))).ravel())
        return np.array(us), np.array(xs)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angle mapped into [-π, π)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def episode_reward(states: np.ndarray) -> float:
    """The paper's fine-tuning reward R_cartpole of one episode.

    states: (K+1, 4) closed-loop states at the control instants 0, dt, ..., K·dt.

    Our reading of the paper's formula, whose indices are ambiguous: t_up is the number of
    steps since the pole last entered the ±15° band and stayed in it until the end, and the
    position penalty is w_pos times the mean of x² over that upright period:
    R = t_up/K − w_pos · mean_{k ≥ K − t_up} x_k², with w_pos = 5/0.39 m⁻².
    R = 0 if the pole does not end upright or |x| exceeds s̄_pos = 0.39 m at any instant.
    """
    states = np.asarray(states, dtype=float)
    n_steps = states.shape[0] - 1
    if n_steps <= 0 or not np.all(np.isfinite(states)) or np.any(np.abs(states[:, 0]) > EPISODE_TRACK_LIMIT):
        return 0.0
    upright = np.abs(wrap_angle(states[:, 1])) <= UPRIGHT_BAND
    if not upright[-1]:
        return 0.0
    outside = np.nonzero(~upright)[0]
    k_up = int(outside[-1]) + 1 if outside.size else 0
    t_up = n_steps - k_up
    w_pos = 5.0 / EPISODE_TRACK_LIMIT
    return t_up / n_steps - w_pos * float(np.mean(states[k_up:, 0] ** 2))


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
        return EpisodeOutcome(episode_reward(episode.states), False)

    def succeeded(self, episode: Episode) -> bool:
        """Upright (±15°) over the last ``hold_s`` seconds and never beyond the track limit."""
        if episode.diverged:
            return False
        k = max(1, round(self.hold_s / episode.dt))
        upright = np.abs(wrap_angle(episode.states[-k:, 1])) <= UPRIGHT_BAND
        return bool(np.all(upright) and np.all(np.abs(episode.states[:, 0]) <= EPISODE_TRACK_LIMIT))
