"""Closed loop of a policy on a plant instance: the plant simulator, the receding-horizon MPC
as a policy, and the episode runner."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from workers.ocp import ParametricOcp, rk4_step
from workers.solve import OcpSolution, call_solver, solve_ocp
from workers.systems.base import System

Policy = Callable[[np.ndarray], np.ndarray]
"""state (nx,) → input (nu,)."""


class Plant:
    """Numerical simulator of a system instance with true parameters θ_true.

    Integrates ẋ = f(x, u; θ_true) with RK4 at ``sim_dt`` under a zero-order-hold input; the
    parameters are clipped to physical values first (see :meth:`System.physical_theta`).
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
        substeps = max(1, round(self.control_dt / sim_dt))
        self._step: ca.Function = rk4_step(system, self.control_dt, substeps)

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
    real-time continuation) and falls back to the full multi-start if that start fails.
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
        xs, us, ss = lay.split(self.previous.w)  # type: ignore[union-attr]
        us = np.vstack([us[1:], us[-1:]])
        xs = np.vstack([xs[1:], xs[-1:]])
        xs[0] = x0
        ss = np.vstack([ss[1:], ss[-1:]])
        return lay.join(xs, us, ss)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        ocp = self.ocp
        sol = None
        if self.previous is not None:
            p = ocp.parameter_vector(x, self.theta)
            out, stats, _ = call_solver(ocp.solver, ocp, p, self._shifted_start(x))
            if stats.get("return_status") == "Solve_Succeeded":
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
