"""The Mini Wheelbot of the paper: a reaction-wheel unicycle balancing on its drive wheel.

State (model order of the robot's public model, see ``shared/reference/wheelbot.md`` §1.1):
s = [ψ, φ, θ, ψ̇, φ̇, θ̇, q_W, q_R, ω_W, ω_R] (yaw, roll, pitch [rad], their rates [rad/s],
drive-wheel angle, reaction-wheel angle relative to the body [rad], wheel speeds [rad/s]).
Input u = [τ_W, τ_R] [N·m], drive and reaction motor torques.

Dynamics M(q) q̈ + b(q, q̇) + g(q, u) + f(q̇) = 0 with q = (ψ, φ, θ, q_W, q_R), transcribed from
the reference (§2), with the 11 tied parameters of §3.1. Yaw has no actuator: it is steered
only through the nonlinear coupling of lean and wheel motion (linearly uncontrollable).

Setpoints. The OCP and the networks see the *error* state: ψ − ψ_ref in place of ψ and
q_W − q_W,ref in place of q_W (both coordinates are cyclic, so shifting them leaves the
dynamics unchanged). A sampled state therefore already is an error, and one network serves
every setpoint; the episode runner subtracts the reference before calling a policy.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cached_property

import casadi as ca
import numpy as np
import scipy.linalg as sla

from workers.systems import (
    BenchmarkSizes,
    CampaignRecipe,
    CampaignTargets,
    Episode,
    EpisodeNoise,
    EpisodeOutcome,
    EpisodeTask,
    LqrResidualStructure,
    NetworkDefaults,
    NetworkSettings,
    OcpSettings,
    Parameter,
    SamplingRegion,
    SoftStateLimit,
    StateFeedback,
    StudyDefaults,
    System,
    feedback_input,
)

G0 = 9.81
"""Gravitational acceleration [m/s²] (the model's 981/100)."""
TORQUE_LIMIT = 0.35
"""|τ_W|, |τ_R| ≤ 0.35 N·m: the deployed AMPC's output clip u_max (reference §5.2, step 5);
the stand-up controllers use up to 0.55 N·m, but balancing and turning run under 0.35."""
TILT_LIMIT = 0.3
"""Soft limit of the OCP on |φ| and |θ| [rad]: well inside the 0.8 rad crash cut-off."""
TERMINAL_TILT_LIMIT = 0.1
"""Soft terminal constraint on |φ_N| and |θ_N| [rad]: the prediction must end near upright."""
HOMOTOPY_SLOPES = (10.0, 25.0, 50.0, 85.0)
"""Friction slopes f_s [s/rad] of the easier OCPs solved before the one at θ (see Wheelbot.homotopy)."""
DEPLOYED_K_PITCH = np.array([-0.4, -0.04, -0.004, -0.003])
"""Deployed pitch gains on (θ, θ̇, q_W, ω_W): τ_W = −K e (reference §5.2, default.json)."""
DEPLOYED_K_ROLL = np.array([-1.3, -0.16, -8e-5, -4e-4])
"""Deployed roll gains on (φ, φ̇, q_R, ω_R): τ_R = −K e (reference §5.2, default.json)."""
RESIDUAL_LIMIT = 0.1
"""|Ũ + G̃ Δθ| ≤ 0.1 N·m: the deployed clip of the networks' correction (reference §5.2, step 4)."""
CONTROL_PERIOD = 0.006
"""The robot evaluates its controller every 6 ms, the torque held in between (reference §5.1)."""
CRASH_ANGLE = 0.8
"""|φ| or |θ| beyond this [rad] is a crash: the deployed controller cuts its torque there
(reference §5.2, α_max) and the paper's reward is −1."""
DEPLOYED_STRUCTURE = LqrResidualStructure(
    feedback=(StateFeedback((2, 5, 6, 8), DEPLOYED_K_PITCH), StateFeedback((1, 4, 7, 9), DEPLOYED_K_ROLL)),
    residual_limit=(RESIDUAL_LIMIT, RESIDUAL_LIMIT),
    cutoff_states=(1, 2),
    cutoff_angle=CRASH_ANGLE,
)
"""The robot's controller around the networks (reference §5.2): u = clip(u_lqr(e) + clip(Ũ + G̃ Δθ,
±0.1), ±0.35), the decoupled deployed gains, u = 0 beyond 0.8 rad of roll or pitch."""

# The nominal values are the identified set of the robot's sysid (reference §3.2, the
# full-precision values of sysid_parameters.json); the bounds are the paper's Appendix 2.
# The paper's {x} wheel-inertia bound (±50e-6) goes to the spin-axis inertia I_Wy_Rx and its
# {y,z} bound (±20e-6) to the transverse one I_Wxz_Ryz (reference, "Parameter bounds").
PARAMETERS = (
    Parameter("m_WR", "kg", 0.154800009999768, 0.05, "mass of either wheel (m_W = m_R)", physical_min=0.01),
    Parameter("m_B", "kg", 0.22470645904855896, 0.1, "mass of the body", physical_min=0.01),
    Parameter(
        "I_Wxz_Ryz",
        "kg m^2",
        6.360999999966876e-05,
        20e-6,
        "transverse inertia of either wheel (I_Wx = I_Wz = I_Ry = I_Rz)",
        physical_min=1e-6,
    ),
    Parameter(
        "I_Wy_Rx",
        "kg m^2",
        0.00010279151990686121,
        50e-6,
        "spin-axis inertia of either wheel (I_Wy = I_Rx)",
        physical_min=1e-6,
    ),
    Parameter("I_Bx", "kg m^2", 0.0001099900000194522, 1e-4, "body inertia about x_B (roll)", physical_min=1e-6),
    Parameter("I_By", "kg m^2", 0.0004500099999982192, 1e-4, "body inertia about y_B (pitch)", physical_min=1e-6),
    Parameter("I_Bz", "kg m^2", 0.0002850099999992028, 1e-4, "body inertia about z_B (yaw)", physical_min=1e-6),
    Parameter("r_W", "m", 0.032, 0.005, "effective radius of the drive wheel", physical_min=0.005),
    Parameter(
        "l_WB", "m", 0.065, 0.005, "wheel centre to body centre of mass (reaction wheel at 2 l_WB)", physical_min=0.005
    ),
    Parameter(
        "fric_magn",
        "N m",
        0.002802071865854826,
        0.01,
        "saturation torque of the yaw friction of the contact patch",
        physical_min=1e-4,
    ),
    Parameter(
        "fric_slope", "s/rad", 119.99742098981706, 50.0, "yaw-rate scale of the friction's tanh", physical_min=1.0
    ),
)


def physical_parameters(theta: ca.SX) -> dict[str, ca.SX]:
    """The 14 mass/inertia/geometry parameters of the generic model from the 11 tied ones
    (reference §3.1), plus the two friction parameters."""
    return {
        "m_W": theta[0],
        "m_B": theta[1],
        "m_R": theta[0],
        "I_Wx": theta[2],
        "I_Wy": theta[3],
        "I_Wz": theta[2],
        "I_Bx": theta[4],
        "I_By": theta[5],
        "I_Bz": theta[6],
        "I_Rx": theta[3],
        "I_Ry": theta[2],
        "I_Rz": theta[2],
        "r_W": theta[7],
        "l_WB": theta[8],
        "f_m": theta[9],
        "f_s": theta[10],
    }


def model_terms(x: ca.SX, u: ca.SX, theta: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """(M (5, 5), b (5,), g (5,), f (5,)) of M q̈ + b + g + f = 0 at state x (10,), input u (2,)
    and parameters θ (11,), exactly as the reference's §2.3–2.6 write them."""
    p = physical_parameters(theta)
    phi, th = x[1], x[2]
    dpsi, dphi, dth, w_w, w_r = x[3], x[4], x[5], x[8], x[9]
    sp, cp, st, ct = ca.sin(phi), ca.cos(phi), ca.sin(th), ca.cos(th)
    r, l_wb = p["r_W"], p["l_WB"]
    i_wx, i_wy, i_wz, i_rx, i_ry, i_rz = p["I_Wx"], p["I_Wy"], p["I_Wz"], p["I_Rx"], p["I_Ry"], p["I_Rz"]

    m_sum = p["m_W"] + p["m_B"] + p["m_R"]
    mu = l_wb * (p["m_B"] + 2 * p["m_R"])
    kappa = l_wb**2 * (p["m_B"] + 4 * p["m_R"])
    a_x, a_y, a_z = p["I_Bx"] + i_rx, p["I_By"] + i_ry, p["I_Bz"] + i_rz
    d = a_x + kappa - a_z
    f_ = a_y + a_z - a_x
    j_w = i_wy + m_sum * r**2
    w_plus, w_minus = i_wx + i_wy - i_wz, i_wy + i_wz - i_wx
    r_plus, r_minus, r_delta = i_rx + i_ry - i_rz, i_rx - i_ry + i_rz, i_ry - i_rz
    mr = mu * r

    big_p = d * ct + mr
    big_y = a_y + kappa + mr * ct
    big_z = j_w + mr * ct
    big_e = a_y - a_x + i_wy - i_wz + m_sum * r**2 + d * ct**2 + 2 * mr * ct
    big_g = f_ + 2 * d * ct**2 + 2 * mr * ct
    big_h = f_ + 2 * d * st**2

    m11 = sp**2 * (a_y + kappa + j_w + 2 * mr * ct) + cp**2 * (i_wz + (a_x + kappa) * st**2 + a_z * ct**2)
    m12 = -cp * st * big_p
    m13 = sp * big_y
    m14 = sp * big_z
    m15 = -i_rx * cp * st
    m22 = i_wx + m_sum * r**2 + a_z + d * ct**2 + 2 * mr * ct
    m25 = i_rx * ct
    m33 = a_y + kappa
    m34 = mr * ct
    zero = ca.SX(0)
    mass = ca.vertcat(
        ca.horzcat(m11, m12, m13, m14, m15),
        ca.horzcat(m12, m22, zero, zero, m25),
        ca.horzcat(m13, zero, m33, m34, zero),
        ca.horzcat(m14, zero, m34, j_w, zero),
        ca.horzcat(m15, m25, zero, zero, i_rx),
    )

    b1 = (
        ca.sin(2 * phi) * big_e * dpsi * dphi
        + 2 * st * (cp**2 * big_p - mr) * dpsi * dth
        + mr * st * dpsi * w_w
        + 2 * r_delta * sp * cp * ct * dpsi * w_r
        + sp * st * big_p * dphi**2
        + cp * big_h * dphi * dth
        + w_minus * cp * dphi * w_w
        + r_plus * sp * st * dphi * w_r
        - mr * sp * st * dth**2
        - r_minus * cp * ct * dth * w_r
    )
    b2 = (
        -sp * cp * big_e * dpsi**2
        - cp * big_g * dpsi * dth
        - cp * (w_plus + m_sum * r**2 + mr * ct) * dpsi * w_w
        - r_minus * sp * st * dpsi * w_r
        - 2 * st * big_p * dphi * dth
        - r_minus * st * dth * w_r
    )
    b3 = (
        -st * (cp**2 * big_p - mr) * dpsi**2
        + cp * big_g * dpsi * dphi
        + mr * sp * st * dpsi * w_w
        + r_plus * cp * ct * dpsi * w_r
        + st * big_p * dphi**2
        + r_plus * st * dphi * w_r
    )
    b4 = (
        -mr * st * dpsi**2
        + cp * (w_plus + 2 * m_sum * r**2 + 2 * mr * ct) * dpsi * dphi
        - 2 * mr * sp * st * dpsi * dth
        - mr * st * dth**2
    )
    b5 = (
        -r_delta * sp * cp * ct * dpsi**2
        + r_minus * sp * st * dpsi * dphi
        - r_plus * cp * ct * dpsi * dth
        - r_plus * st * dphi * dth
    )
    bias = ca.vertcat(b1, b2, b3, b4, b5)

    gravity = ca.vertcat(
        zero,
        -G0 * sp * (m_sum * r + mu * ct),
        u[0] - G0 * mu * cp * st,
        -u[0],
        -u[1],
    )
    friction = ca.vertcat(p["f_m"] * ca.tanh(p["f_s"] * dpsi), zero, zero, zero, zero)
    return mass, bias, gravity, friction


class Wheelbot(System):
    """Balancing in place and yaw steps of the Mini Wheelbot; the paper's second system.

    OCP cost on the error state e (see the module docstring), per unit time:
    eᵀ Q e + uᵀ R u with the weights below; terminal cost: the continuous-time LQR cost-to-go of
    the linearisation at upright for the balancing states, plus a yaw term (the yaw is not
    linearly controllable, so no LQR covers it).
    """

    name = "wheelbot"
    state_names = ("psi", "phi", "theta", "psi_dot", "phi_dot", "theta_dot", "q_W", "q_R", "omega_W", "omega_R")
    state_units = ("rad", "rad", "rad", "rad/s", "rad/s", "rad/s", "rad", "rad", "rad/s", "rad/s")
    input_names = ("tau_W", "tau_R")
    input_units = ("N m", "N m")
    parameters = PARAMETERS
    u_min = (-TORQUE_LIMIT, -TORQUE_LIMIT)
    u_max = (TORQUE_LIMIT, TORQUE_LIMIT)
    soft_limits = (
        SoftStateLimit(state_index=1, limit=TILT_LIMIT, terminal_limit=TERMINAL_TILT_LIMIT),
        SoftStateLimit(state_index=2, limit=TILT_LIMIT, terminal_limit=TERMINAL_TILT_LIMIT),
    )
    # The states the yaw-step task visits: yaw errors of ±π/2 right after a step (with some
    # overshoot), the lean the turn needs, wheel speeds of driving a few wheel turns. q_R is
    # cyclic and not in the cost, so u* does not depend on it; a small range suffices.
    default_region = SamplingRegion(
        lower=(-2.0, -0.15, -0.15, -1.0, -1.5, -1.5, -3.0, -10.0, -20.0, -150.0),
        upper=(2.0, 0.15, 0.15, 1.0, 1.5, 1.5, 3.0, 10.0, 20.0, 150.0),
    )
    # 60 × 20 ms as in the paper; Radau IIA collocation because the yaw-friction pole
    # (≈ −816 s⁻¹) makes explicit RK4 at 20 ms unstable (|hλ| ≈ 16 > 2.8). FATROP: on the same 16
    # states and starts as IPOPT (bench/solvers.py) 2.0× faster per converged start, 1.6× per
    # multi-start sample, 39 against 37 of 48 starts converged, the kept cost 0.8 % lower on average
    # (lower on 5 states, higher on 1), the same FD agreement (6 of 7).
    ocp_settings = OcpSettings(
        dt=0.02, horizon=60, integrator="collocation", collocation_degree=2, starts=3, max_iter=150, solver="fatrop"
    )
    angle_states = ()  # ψ − ψ_ref is not wrapped (as on the robot); φ, θ stay small
    # what the robot runs: its deployed LQR stabilises, the networks add a bounded correction that
    # turns it (near upright the expert is that LQR: u*_0 − u_lqr is 0.002 N·m at the 90th percentile)
    policy_structure = DEPLOYED_STRUCTURE
    policy_dt = CONTROL_PERIOD
    # RK4 at 0.5 ms, compiled: on the task's states (incl. |ω_R| 77 rad/s) one 6 ms step is within
    # 4e-7 of CVODES at rtol 1e-12 (CVODES at its former 1e-9: 4e-8; RK4 at 1 ms: 2e-5), and it
    # costs ~80 µs against CVODES's ~790 µs (tests/test_wheelbot_task.py checks the agreement)
    plant_integrator = "rk4"
    plant_sim_dt = 0.0005
    plant_jit = True
    # The model's three reflections (found by checking all 128 sign patterns of (q, q̇, u) on
    # the dynamics; the diagonal cost, LQR terminal cost and symmetric limits keep them):
    # tilt (φ, θ, q_W, q_R and both torques flip), pitch-yaw (ψ, θ, q_W, τ_W) and roll-yaw
    # (ψ, φ, q_R, τ_R). Coordinates flip with their rates.
    symmetries = (
        ((1, -1, -1, 1, -1, -1, -1, -1, -1, -1), (-1, -1)),
        ((-1, 1, -1, -1, 1, -1, -1, 1, -1, 1), (-1, 1)),
        ((-1, -1, 1, -1, -1, 1, 1, -1, 1, -1), (1, -1)),
    )
    free_states = (7,)  # q_R: cyclic, unweighted (Q = 0) and not in the LQR terminal cost
    # the paper's networks: 100 neurons per layer, 4 and 8 layers, tanh/ReLU mix
    networks = NetworkDefaults(
        action=NetworkSettings((100,) * 4, "relu-tanh", 2e-3),
        sensitivity=NetworkSettings((100,) * 8, "relu-tanh", 1e-3),
    )
    # paper: τ_fail = 3; a crash (|roll| or |pitch| > 0.8 rad) gives −1, below the bounded reward
    # R / (1 − R) > −1 of every run that stays up (see episode_reward); L_init is not given for
    # it, so BoTorch's 0.8
    study = StudyDefaults(length_init=0.8, failure_tolerance=3, failure_reward=-1.0)
    # The Mini Wheelbot's randomness (our estimates from its sensors, not the paper's figures): it
    # is released by hand near upright (±0.02 rad of roll and pitch, ±0.05 rad of yaw, small
    # rates); the IMU's attitude estimate is good to about 2 mrad and the gyro's rates to
    # 0.02 rad/s, yaw (integrated gyro) to 5 mrad; the wheel encoders give 1 mrad and, by
    # differences at 6 ms, 0.05 rad/s; the motors' torque ripple is about 0.005 N m (1.5 % of 0.35).
    episode_noise = EpisodeNoise(
        initial_spread=(0.05, 0.02, 0.02, 0.05, 0.05, 0.05, 0.0, 0.0, 0.0, 0.0),
        measurement_std=(5e-3, 2e-3, 2e-3, 0.02, 0.02, 0.02, 1e-3, 1e-3, 0.05, 0.05),
        input_std=(5e-3, 5e-3),
    )
    # a sample takes seconds: small phases
    # issue 23's targets for the robot: up on 95 of 100 plants told θ_nom, the expert's nominal reward
    # within 0.05, an adaptation whose interval lies above 0; the recipe of the shipped model's data
    # (task runs, Sobolev 0.1, smoothness 1) at the sizes that fit 5 core-hours
    campaign_targets = CampaignTargets(crash_free=0.95, success_true=0.0, gain_above=0.0, nominal_margin=0.05)
    # the shipped model's recipe as one job a round: short runs from just before a turn on many
    # plants (what kept it up), and now and then a whole task run (~40 % of the samples)
    campaign_recipe = CampaignRecipe(
        first_samples={"task": 8800},
        round_samples={"task": 2200},
        rollout_steps=120,
        whole_task_share=0.07,
        shard_size=1100,
        epochs=200,
        batch_size=128,
        sobolev_weight=0.1,
        sensitivity_smoothness=1.0,
    )
    benchmark = BenchmarkSizes(
        samples=8,
        fd_samples=4,
        shard_size=2,
        split_samples=4,
        target_rate=400,
        reference="the paper's ~41/core-hour (3.5 M samples in 86,000 core-hours)",
        reference_rate=3.5e6 / 86_000,
    )

    # Q: yaw error dominates (the task), tilt next; wheel angle keeps the robot in place;
    # wheel speeds lightly, so that the reaction wheel does not spin up without bound.
    q_weights = (2.0, 1.0, 1.0, 0.01, 0.02, 0.02, 0.05, 0.0, 1e-3, 1e-6)
    r_weights = (20.0, 20.0)
    terminal_yaw_factor = 5.0
    """Terminal yaw weight = this × Q_ψ [per rad²]: the turn must be (nearly) done in 1.2 s."""

    def task(self) -> WheelbotYawSteps:
        return WheelbotYawSteps()

    def dynamics(self, x: ca.SX, u: ca.SX, theta: ca.SX) -> ca.SX:
        mass, bias, gravity, friction = model_terms(x, u, theta)
        qdd = -ca.solve(mass, bias + gravity + friction)
        return ca.vertcat(x[3], x[4], x[5], qdd[0], qdd[1], qdd[2], x[8], x[9], qdd[3], qdd[4])

    @cached_property
    def _row_scale(self) -> np.ndarray:
        """1 / diag M at upright for θ_nom: makes the implicit equations' rows ≈ q̈ − q̈(x, u)."""
        x, th = ca.SX.sym("x", self.nx), ca.SX.sym("t", self.n_theta)
        mass = ca.Function("mass", [x, th], [model_terms(x, ca.SX.zeros(self.nu), th)[0]])
        return 1.0 / np.diag(np.asarray(mass(np.zeros(self.nx), self.theta_nominal)))

    def implicit_dynamics(self, x: ca.SX, xdot: ca.SX, u: ca.SX, theta: ca.SX) -> ca.SX:
        """[q̇-part of ẋ − (ψ̇, φ̇, θ̇, ω_W, ω_R); (M q̈ + b + g + f) / diag M(0)]: the model's own
        implicit form (reference §2.1), without the symbolic M⁻¹ of :meth:`dynamics`."""
        mass, bias, gravity, friction = model_terms(x, u, theta)
        qdd = ca.vertcat(xdot[3], xdot[4], xdot[5], xdot[8], xdot[9])
        motion = self._row_scale * (ca.mtimes(mass, qdd) + bias + gravity + friction)
        kin = ca.vertcat(xdot[0] - x[3], xdot[1] - x[4], xdot[2] - x[5], xdot[6] - x[8], xdot[7] - x[9])
        return ca.vertcat(kin[0], kin[1], kin[2], motion[0], motion[1], motion[2], kin[3], kin[4], motion[3], motion[4])

    def stage_cost(self, x: ca.SX, u: ca.SX) -> ca.SX:
        q, r = np.asarray(self.q_weights), np.asarray(self.r_weights)
        return self.ocp_settings.dt * (ca.dot(q, x**2) + ca.dot(r, u**2))

    @cached_property
    def balance_states(self) -> np.ndarray:
        """Indices of the states of the balancing subsystem: (φ, θ, φ̇, θ̇, q_W, ω_W, ω_R).
        At upright ψ, ψ̇ and q_R do not enter their linearised dynamics."""
        return np.array([1, 2, 4, 5, 6, 8, 9])

    def linearisation(self, theta: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(A (10, 10), B (10, 2)) of ẋ = f(x, u; θ) at upright rest, θ default θ_nom."""
        x, u, th = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu), ca.SX.sym("t", self.n_theta)
        f = self.dynamics(x, u, th)
        jac = ca.Function("linearisation", [x, u, th], [ca.jacobian(f, x), ca.jacobian(f, u)])
        a, b = jac(np.zeros(self.nx), np.zeros(self.nu), self.theta_nominal if theta is None else theta)
        return np.asarray(a), np.asarray(b)

    @cached_property
    def lqr(self) -> tuple[np.ndarray, np.ndarray]:
        """(P (7, 7), K (2, 7)) of the continuous-time LQR of the balancing subsystem at θ_nom
        with the OCP's Q and R: cost-to-go eᵀPe and feedback u = −K e on :attr:`balance_states`."""
        a, b = self.linearisation()
        idx = self.balance_states
        a_s, b_s = a[np.ix_(idx, idx)], b[idx]
        q = np.diag(np.asarray(self.q_weights)[idx])
        r = np.diag(self.r_weights)
        p = sla.solve_continuous_are(a_s, b_s, q, r)
        return p, np.linalg.solve(r, b_s.T @ p)

    def terminal_cost(self, x: ca.SX) -> ca.SX:
        p, _ = self.lqr
        xb = ca.vertcat(*[x[int(i)] for i in self.balance_states])
        return ca.bilin(p, xb, xb) + self.terminal_yaw_factor * self.q_weights[0] * x[0] ** 2

    def lqr_input(self, x: np.ndarray) -> np.ndarray:
        """u = −K e of the balancing LQR, clipped to the torque limits: (2,) N·m."""
        _, k = self.lqr
        return np.clip(-k @ np.asarray(x)[self.balance_states], self.u_min, self.u_max)

    def deployed_lqr_input(self, x: np.ndarray) -> np.ndarray:
        """The robot's decoupled feedback of §5.2 (default.json gains) on the model state, clipped
        to the torque limits: (2,) N·m."""
        return np.clip(feedback_input(DEPLOYED_STRUCTURE, x, self.nu), self.u_min, self.u_max)

    def homotopy(self, theta: np.ndarray) -> list[np.ndarray]:
        """θ with the friction slope f_s raised in steps 10 → 25 → 50 → 85 → f_s s/rad.

        The yaw friction f_m tanh(f_s ψ̇) is nearly Coulomb at the identified f_s ≈ 120 s/rad:
        Newton steps across its kink overshoot, and IPOPT rarely converges from a rollout
        (measured: 2 of 6 states within 300 iterations). With f_s = 10 it converges in
        30–170 iterations, and warm-started re-solves carry that solution to f_s (measured on
        10 region states × 3 starts: 18 converged starts with these four steps, 15 with 10 → 35)."""
        theta = np.asarray(theta, dtype=float)
        path = []
        for slope in HOMOTOPY_SLOPES:
            if slope < theta[10]:
                easier = theta.copy()
                easier[10] = slope
                path.append(easier)
        return [*path, theta]

    def initial_guesses(
        self,
        x0: np.ndarray,
        rng: np.random.Generator,
        count: int,
        step: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """Rollouts of stabilising feedbacks: the robot's deployed gains, the balancing LQR, then
        the deployed gains with seeded input noise. The gentler deployed gains first: from fast
        states the LQR saturates and its rollout falls over (measured on 10 region states: the
        deployed-gain start converged in 5, the LQR start in 2). A zero-input rollout from a tilt falls over and
        IPOPT rarely recovers from it (measured: no converged zero-input start in 8 states), so
        it is not among them. The yaw cannot be steered linearly, so every start leaves the turn
        to IPOPT; the starts differ in the balancing manoeuvre they begin from."""
        n = self.ocp_settings.horizon

        def rollout(law: Callable[[np.ndarray], np.ndarray], noise: float) -> tuple[np.ndarray, np.ndarray]:
            xs, us = [np.asarray(x0, dtype=float)], []
            for _ in range(n):
                u = law(xs[-1]) + noise * rng.uniform(-TORQUE_LIMIT, TORQUE_LIMIT, size=self.nu)
                u = np.clip(u, self.u_min, self.u_max)
                x_next = np.asarray(step(xs[-1], u)).ravel()
                if not np.all(np.isfinite(x_next)):
                    return np.array(us + [u] * (n - len(us))), None  # type: ignore[return-value]
                us.append(u)
                xs.append(x_next)
            return np.array(us), np.array(xs)

        guesses: list[tuple[np.ndarray, np.ndarray | None]] = [
            rollout(self.deployed_lqr_input, 0.0),
            rollout(self.lqr_input, 0.0),
        ]
        while len(guesses) < count:
            guesses.append(rollout(self.deployed_lqr_input, 0.3))
        return guesses[:count]


W_YAW_ROLL_PITCH = (1.0, 0.001, 0.01)
"""w_yrp of the paper's reward, per rad², for (yaw, roll, pitch) errors."""
W_WHEEL = 0.1
"""w_wheel of the paper's reward, per rad², on the drive-wheel angle error q_W − q_W,ref."""
SETPOINT_PERIOD = 5.0
"""Seconds between yaw steps (reference §5.4: the counter switches every 5000 ms)."""
YAW_SETPOINTS = (0.0, np.pi / 2, 0.0, -np.pi / 2, 0.0)
"""ψ_ref of the five 5 s windows of the robot's BO experiment (reference §5.4)."""
EPISODE_DURATION = 22.0
"""The paper's episode length [s]: the four 90° steps at 5, 10, 15, 20 s and 2 s after the last."""


def yaw_reference(t: float) -> float:
    """ψ_ref(t) [rad]: 0 up to 5 s, +π/2 in (5, 10], 0 in (10, 15], −π/2 in (15, 20], then 0.
    The steps are immediate, as on the robot (whose counter of upright milliseconds is the
    time here, since a simulated episode starts upright)."""
    window = int(np.clip(np.ceil(t / SETPOINT_PERIOD - 1e-9) - 1, 0, len(YAW_SETPOINTS) - 1))
    return float(YAW_SETPOINTS[window])


def reference_state(t: float) -> np.ndarray:
    """The setpoint (10,) at time t: ψ_ref(t) in the yaw entry, every other entry 0 (the
    drive-wheel angle's setpoint q_W,ref is 0 in the BO experiment)."""
    ref = np.zeros(10)
    ref[0] = yaw_reference(t)
    return ref


def crashed(states: np.ndarray) -> bool:
    """|φ| or |θ| above 0.8 rad at any instant, or a non-finite state."""
    states = np.asarray(states, dtype=float)
    return bool(not np.all(np.isfinite(states)) or np.any(np.abs(states[:, 1:3]) > CRASH_ANGLE))


def paper_reward(states: np.ndarray, references: np.ndarray) -> float:
    """The paper's fine-tuning reward R of one wheelbot episode that stays up, unbounded below.

    states, references: (K+1, 10) at the control instants 0, dt, …, K·dt.
    R = −(1/K) Σ_{k=1..K} [w_yrp · (s_yrp(k) − s_yrp,ref(k))² + w_wheel · s_wheel(k)²], the mean
    over the states the controller produced (k ≥ 1), with s_yrp = (ψ, φ, θ) and s_wheel the
    drive-wheel angle error q_W − q_W,ref (the robot is to turn in place).
    """
    err = np.asarray(states, dtype=float)[1:] - np.asarray(references, dtype=float)[1:]
    w = np.asarray(W_YAW_ROLL_PITCH)
    per_step = err[:, :3] ** 2 @ w + W_WHEEL * err[:, 6] ** 2
    return -float(np.mean(per_step))


def episode_reward(states: np.ndarray, references: np.ndarray) -> float:
    """The reward of one wheelbot episode: R_b = R / (1 − R) ∈ (−1, 0] of the paper's R
    (:func:`paper_reward`) for a run that stays up, −1 on a crash.

    The paper scores a crash −1 and a run R; its runs lay at R ≈ −0.2…−0.1, far above −1. But R is
    unbounded below: the deployed LQR alone, balancing without turning, gets R = −1.12, and runs
    that stay up with R = −31 and −139 were measured, so with R itself a tuner would prefer a crash
    to a robot that balances. R_b is monotone in R (the same ranking of runs that stay up), close
    to R where R is small (−0.2…−0.1 becomes −0.17…−0.09; the LQR alone −0.53) and reaches −1
    only as R → −∞: the paper's crash reward −1 is kept and ranks below every run that stays up.
    (exp(R) − 1 bounds R as well, but it rounds to −1.0, a crash's, for every R below −37.)
    """
    states = np.asarray(states, dtype=float)
    if states.shape[0] < 2 or crashed(states):
        return -1.0
    r = paper_reward(states, references)
    return r / (1.0 - r)


def settled_yaw_error(states: np.ndarray, references: np.ndarray, dt: float, window_s: float = 1.0) -> float:
    """Mean |ψ − ψ_ref| [rad] over the last ``window_s`` before each step and before the end:
    how well every setpoint was reached."""
    err = np.abs(np.asarray(states)[:, 0] - np.asarray(references)[:, 0])
    n = err.size
    ends = [round(SETPOINT_PERIOD * (i + 1) / dt) for i in range(len(YAW_SETPOINTS))] + [n - 1]
    k = max(1, round(window_s / dt))
    chunks = [err[max(0, e - k + 1) : e + 1] for e in sorted(set(ends)) if e < n]
    return float(np.mean(np.concatenate(chunks)))


class WheelbotYawSteps(EpisodeTask):
    """The wheelbot's episode: 22 s balancing in place from upright at rest through the four
    90° yaw steps of the robot's BO experiment; the paper's reward bounded, R / (1 − R), −1 on a
    crash (see :func:`episode_reward`)."""

    duration_s = EPISODE_DURATION
    start_label = "upright"
    success_yaw_error = 0.1
    """An episode succeeds without a crash and with a settled yaw error below this [rad]."""

    def initial_state(self) -> np.ndarray:
        return np.zeros(10)

    def reference(self) -> Callable[[float], np.ndarray]:
        return reference_state

    def setpoint_changes(self) -> tuple[float, ...]:
        return tuple(SETPOINT_PERIOD * k for k in range(1, len(YAW_SETPOINTS)))

    def stop(self) -> Callable[[np.ndarray], bool]:
        return lambda x: bool(np.any(np.abs(x[1:3]) > CRASH_ANGLE))

    def outcome(self, episode: Episode) -> EpisodeOutcome:
        if episode.diverged:
            return EpisodeOutcome(-1.0, True, "the simulation diverged")
        if crashed(episode.states):
            return EpisodeOutcome(-1.0, True, f"crashed: |roll| or |pitch| > {CRASH_ANGLE} rad")
        return EpisodeOutcome(episode_reward(episode.states, episode.references), False)

    def succeeded(self, episode: Episode) -> bool:
        if episode.diverged or crashed(episode.states):
            return False
        return self.metrics(episode)["settled_yaw_error"] < self.success_yaw_error

    def metrics(self, episode: Episode) -> dict[str, float]:
        """settled_yaw_error [rad] (see :func:`settled_yaw_error`) and paper_reward (the paper's
        unbounded R, see :func:`paper_reward`), both NaN after a crash; upright_s: time until
        the crash (the whole episode without one) [s]."""
        upright = (len(episode.states) - 1) * episode.dt
        if episode.diverged or crashed(episode.states):
            return {"settled_yaw_error": float("nan"), "paper_reward": float("nan"), "upright_s": upright}
        return {
            "settled_yaw_error": settled_yaw_error(episode.states, episode.references, episode.dt),
            "paper_reward": paper_reward(episode.states, episode.references),
            "upright_s": upright,
        }
