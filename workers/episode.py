"""Closed loop of a policy on a plant instance: the plant simulator, the receding-horizon MPC
as a policy, and the episode runner."""

from __future__ import annotations

import atexit
import functools
import logging
import shutil
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from workers.ocp import ParametricOcp, rk4_step
from workers.solve import OcpSolution, solve_continued, solve_ocp
from workers.systems.base import System
from workers.systems.defaults import EpisodeNoise

Policy = Callable[[np.ndarray], np.ndarray]
"""state (nx,) → input (nu,)."""

log = logging.getLogger("paampc.episode")


_JIT_STEPS: dict[tuple[type, float], ca.Function] = {}
_JIT_LOCK = threading.Lock()


@functools.cache
def _jit_directory() -> str:
    """This process's folder of compiled plant steps (CasADi writes .c/.so there), removed at exit."""
    path = tempfile.mkdtemp(prefix="paampc-jit-")
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path + "/"


def _jit_rk4_substep(system: System, h: float) -> ca.Function:
    """One RK4 step of h seconds, compiled once per process and system type (~0.5 s), else
    interpreted by CasADi's VM (no C compiler)."""
    key = (type(system), h)
    with _JIT_LOCK:
        if key not in _JIT_STEPS:
            step = rk4_step(system, h, 1)
            # the folder goes at exit; CasADi's own clean-up would run after that and warn
            options = {"flags": ["-O2"], "directory": _jit_directory(), "cleanup": False}
            try:
                _JIT_STEPS[key] = ca.Function(
                    f"{system.name}_rk4_jit",
                    step.sx_in(),
                    step.call(step.sx_in()),
                    step.name_in(),
                    step.name_out(),
                    {
                        "jit": True,
                        "compiler": "shell",
                        "jit_name": "plant",
                        "jit_cleanup": False,
                        "jit_options": options,
                    },
                )
            except RuntimeError as exc:  # no C compiler here: the same step, interpreted
                log.warning("compiling the %s plant failed (%s); it runs interpreted", system.name, exc)
                _JIT_STEPS[key] = step
        return _JIT_STEPS[key]


def jit_rk4_step(system: System, dt: float, substeps: int) -> ca.Function:
    """F(x, u, θ) → x⁺: like :func:`workers.ocp.rk4_step`, each substep a compiled function."""
    step = _jit_rk4_substep(system, dt / substeps)
    x, u, th = ca.MX.sym("x", system.nx), ca.MX.sym("u", system.nu), ca.MX.sym("theta", system.n_theta)
    xk = x
    for _ in range(substeps):
        xk = step(xk, u, th)
    return ca.Function("F", [x, u, th], [xk], ["x", "u", "theta"], ["x_next"])


def cvodes_step(system: System, dt: float, rtol: float = 1e-9, atol: float = 1e-10) -> ca.Function:
    """F(x, u, θ) → x⁺: SUNDIALS CVODES (adaptive BDF with Newton iterations) over ``dt``
    with u held constant; stiff-safe where a fixed explicit step is not."""
    x = ca.SX.sym("x", system.nx)
    u = ca.SX.sym("u", system.nu)
    th = ca.SX.sym("theta", system.n_theta)
    dae = {"x": x, "u": u, "p": th, "ode": system.dynamics(x, u, th)}
    integ = ca.integrator("plant", "cvodes", dae, 0.0, dt, {"reltol": rtol, "abstol": atol})
    xm, um, tm = ca.MX.sym("x", system.nx), ca.MX.sym("u", system.nu), ca.MX.sym("theta", system.n_theta)
    return ca.Function("F", [xm, um, tm], [integ(x0=xm, u=um, p=tm)["xf"]], ["x", "u", "theta"], ["x_next"])


class Plant:
    """Numerical simulator of a system instance with true parameters θ_true.

    Integrates ẋ = f(x, u; θ_true) under a zero-order-hold input, with RK4 at ``sim_dt``
    (default the system's ``plant_sim_dt``; compiled where ``plant_jit``) or, for a system whose
    ``plant_integrator`` is ``cvodes`` (stiff dynamics), adaptively with CVODES; the parameters
    are clipped to physical values first (see :meth:`System.physical_theta`).
    """

    def __init__(
        self,
        system: System,
        theta_true: np.ndarray | None = None,
        control_dt: float | None = None,
        sim_dt: float | None = None,
    ) -> None:
        self.system = system
        self.theta = system.physical_theta(system.theta_nominal if theta_true is None else np.asarray(theta_true))
        self.control_dt = control_dt or system.ocp_settings.dt
        if system.plant_integrator == "cvodes":
            self._step: ca.Function = cvodes_step(system, self.control_dt)
        else:
            substeps = max(1, round(self.control_dt / (sim_dt or system.plant_sim_dt)))
            rk4 = jit_rk4_step if system.plant_jit else rk4_step
            self._step = rk4(system, self.control_dt, substeps)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State after one control interval from x under input u held constant (all NaN if
        the integrator gave up, which the episode runner records as a divergence)."""
        try:
            return np.asarray(self._step(x, u, self.theta)).ravel()
        except RuntimeError:  # CVODES: too much work / convergence failure on a runaway state
            return np.full(self.system.nx, np.nan)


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
    plant: Plant,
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
    sys = plant.system
    n_steps = round(duration / plant.control_dt)
    lo, hi = np.asarray(sys.u_min), np.asarray(sys.u_max)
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


class MpcPolicy:
    """The receding-horizon MPC at a given θ: the exact controller the networks approximate.

    Each call starts IPOPT from the previous solution shifted by one interval (the standard
    real-time continuation, :func:`workers.solve.solve_continued`); if that start fails, it
    follows the system's homotopy from the same start, and only then falls back to the full
    multi-start. ``previous`` is the last call's solution (with its timing) and ``continued``
    whether it came from the continuation.
    """

    def __init__(self, ocp: ParametricOcp, theta: np.ndarray | None = None, seed: int = 0) -> None:
        self.ocp = ocp
        self.theta = ocp.system.theta_nominal if theta is None else np.asarray(theta, dtype=float)
        self.seed = seed
        self.previous: OcpSolution | None = None
        self.continued = False
        self.fallbacks = 0
        """How many steps needed the multi-start because the shifted start failed."""

    def __call__(self, x: np.ndarray) -> np.ndarray:
        sol = None
        if self.previous is not None:
            sol = solve_continued(self.ocp, x, self.theta, self.previous)
        self.continued = sol is not None and sol.converged
        if not self.continued:
            self.fallbacks += self.previous is not None
            sol = solve_ocp(self.ocp, x, self.theta, seed=self.seed)
        self.previous = sol
        return self.ocp.layout.split(sol.w)[1][0]  # type: ignore[union-attr]
