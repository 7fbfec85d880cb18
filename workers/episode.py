"""Closed loop of a policy on a plant instance: the plant simulator, the receding-horizon MPC
as a policy, and the episode runner."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from workers.ocp import ParametricOcp, rk4_step
from workers.solve import SUCCESS_STATUSES, OcpSolution, call_solver, solve_along, solve_ocp
from workers.systems.base import System

Policy = Callable[[np.ndarray], np.ndarray]
"""state (nx,) → input (nu,)."""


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

    Integrates ẋ = f(x, u; θ_true) under a zero-order-hold input, with RK4 at ``sim_dt`` or, for
    a system whose ``plant_integrator`` is ``cvodes`` (stiff dynamics), adaptively with CVODES;
    the parameters are clipped to physical values first (see :meth:`System.physical_theta`).
    """

    def __init__(
        self,
        system: System,
        theta_true: np.ndarray | None = None,
        control_dt: float | None = None,
        sim_dt: float = 0.005,
    ) -> None:
        self.system = system
        self.theta = system.physical_theta(system.theta_nominal if theta_true is None else np.asarray(theta_true))
        self.control_dt = control_dt or system.ocp_settings.dt
        if system.plant_integrator == "cvodes":
            self._step: ca.Function = cvodes_step(system, self.control_dt)
        else:
            self._step = rk4_step(system, self.control_dt, max(1, round(self.control_dt / sim_dt)))

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State after one control interval from x under input u held constant."""
        return np.asarray(self._step(x, u, self.theta)).ravel()


@dataclass
class Episode:
    """One closed-loop run: states (K+1, nx) at the control instants, inputs (K, nu)."""

    states: np.ndarray
    inputs: np.ndarray
    dt: float
    diverged: bool
    """The state became non-finite or absurdly large and the run was stopped."""


def run_episode(plant: Plant, policy: Policy, x0: np.ndarray, duration: float) -> Episode:
    """Run ``policy`` on ``plant`` from x0 for ``duration`` seconds, inputs clipped to bounds."""
    sys = plant.system
    n_steps = round(duration / plant.control_dt)
    lo, hi = np.asarray(sys.u_min), np.asarray(sys.u_max)
    xs = [np.asarray(x0, dtype=float)]
    us = []
    for _ in range(n_steps):
        u = np.clip(np.asarray(policy(xs[-1]), dtype=float).ravel(), lo, hi)
        x_next = plant.step(xs[-1], u)
        us.append(u)
        xs.append(x_next)
        if not np.all(np.isfinite(x_next)) or np.max(np.abs(x_next)) > 1e6:
            return Episode(np.array(xs), np.array(us), plant.control_dt, True)
    return Episode(np.array(xs), np.array(us), plant.control_dt, False)


class MpcPolicy:
    """The receding-horizon MPC at a given θ: the exact controller the networks approximate.

    Each call starts IPOPT from the previous solution shifted by one interval (the standard
    real-time continuation); if that start fails, it follows the system's homotopy
    (:meth:`System.homotopy`) from the same start, and only then falls back to the full
    multi-start.
    """

    def __init__(self, ocp: ParametricOcp, theta: np.ndarray | None = None, seed: int = 0) -> None:
        self.ocp = ocp
        self.theta = ocp.system.theta_nominal if theta is None else np.asarray(theta, dtype=float)
        self.seed = seed
        self.previous: OcpSolution | None = None
        self.fallbacks = 0
        """How many steps needed the multi-start because the shifted start failed."""

    def _shifted_start(self, x0: np.ndarray) -> np.ndarray:
        lay = self.ocp.layout
        w = self.previous.w  # type: ignore[union-attr]
        xs, us, ss = lay.split(w)
        us = np.vstack([us[1:], us[-1:]])
        xs = np.vstack([xs[1:], xs[-1:]])
        xs[0] = x0
        ss = np.vstack([ss[1:], ss[-1:]])
        cs = lay.stages(w)
        return lay.join(xs, us, ss, np.concatenate([cs[1:], cs[-1:]]) if lay.n_stages else None)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        ocp = self.ocp
        sol = None
        if self.previous is not None:
            w0 = self._shifted_start(x)
            out, stats, _ = call_solver(ocp.solver, ocp, ocp.parameter_vector(x, self.theta), w0)
            path = ocp.system.homotopy(self.theta)
            if stats.get("return_status") not in SUCCESS_STATUSES and len(path) > 1:
                out, stats, _, _ = solve_along(ocp, x, path, w0)
            if stats.get("return_status") in SUCCESS_STATUSES:
                sol = out
        if sol is None:
            self.fallbacks += self.previous is not None
            full = solve_ocp(ocp, x, self.theta, seed=self.seed)
            self.previous = full
            return ocp.layout.split(full.w)[1][0]
        w = np.asarray(sol["x"]).ravel()
        self.previous = OcpSolution(
            x,
            self.theta,
            w,
            np.asarray(sol["lam_g"]).ravel(),
            np.asarray(sol["lam_x"]).ravel(),
            float(sol["f"]),
            "Solve_Succeeded",
            0,
            0.0,
            1,
        )
        return ocp.layout.split(w)[1][0]
