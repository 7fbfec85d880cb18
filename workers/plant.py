"""The plant: the numerical simulator of a system instance that the episodes close their loop
on, with RK4 (compiled where a system asks for it) or CVODES for stiff dynamics."""

from __future__ import annotations

import atexit
import functools
import logging
import shutil
import tempfile
import threading

import casadi as ca
import numpy as np

from workers.ocp import rk4_step
from workers.systems.base import System

log = logging.getLogger("paampc.plant")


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

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(u_min, u_max) of the system: what the closed loop clips every input to."""
        return np.asarray(self.system.u_min), np.asarray(self.system.u_max)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State after one control interval from x under input u held constant (all NaN if
        the integrator gave up, which the episode runner records as a divergence)."""
        try:
            return np.asarray(self._step(x, u, self.theta)).ravel()
        except RuntimeError:  # CVODES: too much work / convergence failure on a runaway state
            return np.full(self.system.nx, np.nan)
