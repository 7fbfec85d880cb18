"""Multi-start solution of the parametric OCP with IPOPT."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from workers.ocp import ParametricOcp

SUCCESS_STATUSES = frozenset({"Solve_Succeeded"})
"""IPOPT return statuses accepted as a converged local optimum (``Solved_To_Acceptable_Level``
is not: its loose tolerance would corrupt the active set the sensitivities are read from)."""


@dataclass
class StartRecord:
    """What one start of the multi-start did."""

    guess: int
    return_status: str
    iterations: int
    cost: float
    solve_time_s: float


@dataclass
class OcpSolution:
    """A solution of the OCP at (x0, θ), with how it was found.

    w: (n_w,) primal solution; lam_g: (n_g,) and lam_x: (n_w,) multipliers (CasADi signs:
    positive at an upper bound, negative at a lower bound).
    """

    x0: np.ndarray
    theta: np.ndarray
    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    cost: float
    return_status: str
    iterations: int
    solve_time_s: float
    """Wall time of all starts together [s]."""
    starts_used: int
    starts: list[StartRecord] = field(default_factory=list)

    @property
    def converged(self) -> bool:
        return self.return_status in SUCCESS_STATUSES


def call_solver(solver, ocp: ParametricOcp, p: np.ndarray, w0: np.ndarray, lam_g0=None, lam_x0=None):
    """One IPOPT call with all bounds passed explicitly; returns (outputs, stats, wall time [s])."""
    args = {"x0": w0, "p": p, "lbx": ocp.lbw, "ubx": ocp.ubw, "lbg": ocp.lbg, "ubg": ocp.ubg}
    if lam_g0 is not None:
        args["lam_g0"] = lam_g0
        args["lam_x0"] = lam_x0
    t0 = time.perf_counter()
    out = solver(**args)
    elapsed = time.perf_counter() - t0
    stats = solver.stats()
    return out, stats, elapsed


def solve_along(ocp: ParametricOcp, x0: np.ndarray, path: list[np.ndarray], w0: np.ndarray):
    """Cold solve at path[0] from the primal start w0, then warm-started solves along the rest
    of the path (a homotopy whose last θ is the one wanted); stops at the first failure.

    Returns (outputs, stats, iterations of all solves, wall time [s]) of the last solve made.
    """
    out, stats, elapsed = call_solver(ocp.solver, ocp, ocp.parameter_vector(x0, path[0]), w0)
    iterations = int(stats.get("iter_count", -1))
    for theta_k in path[1:]:
        if stats.get("return_status") not in SUCCESS_STATUSES:
            break
        lam_g, lam_x = np.asarray(out["lam_g"]).ravel(), np.asarray(out["lam_x"]).ravel()
        w_k = np.asarray(out["x"]).ravel()
        out, stats, dt_k = call_solver(ocp.warm_solver, ocp, ocp.parameter_vector(x0, theta_k), w_k, lam_g, lam_x)
        iterations += int(stats.get("iter_count", -1))
        elapsed += dt_k
    return out, stats, iterations, elapsed


def solve_ocp(
    ocp: ParametricOcp,
    x0: np.ndarray,
    theta: np.ndarray,
    seed: int = 0,
    starts: int | None = None,
) -> OcpSolution:
    """Solve the OCP from x0 at θ by deterministic multi-start and keep the lowest cost.

    The system's structured guesses come first, seeded random ones after. From each guess the
    system's homotopy (:meth:`System.homotopy`) is followed to θ; its last OCP is the one at θ. Multi-start stops
    early once ``min_agreeing`` converged starts reach the best cost within ``agree_tol``.
    x0: (nx,) initial state; theta: (n_theta,) MPC parameters.
    """
    st = ocp.settings
    max_starts = starts or st.starts
    rng = np.random.default_rng(seed)
    nominal = ocp.system.theta_nominal
    guesses = ocp.system.initial_guesses(
        np.asarray(x0), rng, max_starts, lambda x, u: np.asarray(ocp.step(x, u, nominal)).ravel()
    )
    records: list[StartRecord] = []
    best = None
    t_all = time.perf_counter()
    path = ocp.system.homotopy(theta)
    for i, (u_guess, x_guess) in enumerate(guesses):
        w0 = ocp.initial_point(x0, u_guess, path[0], x_guess)
        out, stats, iterations, elapsed = solve_along(ocp, x0, path, w0)
        status = str(stats.get("return_status", "unknown"))
        cost = float(out["f"])
        records.append(StartRecord(i, status, iterations, cost, elapsed))
        if status in SUCCESS_STATUSES and np.isfinite(cost) and (best is None or cost < best[0]):
            best = (cost, out, stats, status)
        if best is not None:
            ok_costs = [r.cost for r in records if r.return_status in SUCCESS_STATUSES]
            agreeing = sum(abs(c - best[0]) <= st.agree_tol * max(1.0, abs(best[0])) for c in ok_costs)
            if agreeing >= st.min_agreeing:
                break
    total = time.perf_counter() - t_all
    # without a converged start keep the last start's point, so the failure can be inspected
    cost, out, status = (
        (best[0], best[1], best[3]) if best is not None else (records[-1].cost, out, records[-1].return_status)
    )
    return OcpSolution(
        np.asarray(x0, float),
        np.asarray(theta, float),
        np.asarray(out["x"]).ravel(),
        np.asarray(out["lam_g"]).ravel(),
        np.asarray(out["lam_x"]).ravel(),
        cost,
        status,
        sum(r.iterations for r in records),
        total,
        len(records),
        records,
    )


def _shift_layout(ocp: ParametricOcp, w: np.ndarray, first_state: np.ndarray | None) -> np.ndarray:
    """A vector in the variables' layout (a primal point or its bound multipliers) shifted by one
    interval, its last interval repeated; ``first_state`` replaces the first node's state."""
    lay = ocp.layout
    xs, us, ss = lay.split(w)
    xs = np.vstack([xs[1:], xs[-1:]])
    if first_state is not None:
        xs[0] = first_state
    us = np.vstack([us[1:], us[-1:]])
    ss = np.vstack([ss[1:], ss[-1:]])
    cs = lay.stages(w)
    return lay.join(xs, us, ss, np.concatenate([cs[1:], cs[-1:]]) if lay.n_stages else None)


def shifted_start(ocp: ParametricOcp, previous: OcpSolution, x0: np.ndarray) -> np.ndarray:
    """The primal start of the next control step: ``previous``'s trajectory shifted by one
    interval (its last interval repeated) with its first state replaced by x0 (the real-time
    continuation of receding-horizon MPC)."""
    return _shift_layout(ocp, previous.w, x0)


def shifted_multipliers(ocp: ParametricOcp, previous: OcpSolution) -> tuple[np.ndarray, np.ndarray]:
    """``previous``'s multipliers (lam_g, lam_x) shifted by one interval like its trajectory. The
    constraints are [initial state | one dynamics block per interval | per soft limit, two rows of
    one entry per node]; the bounds' multipliers follow the variables' layout."""
    n, nx = ocp.settings.horizon, ocp.system.nx
    lam = previous.lam_g
    block = (ocp.layout.n_stages + 1) * nx
    dyn = lam[nx : nx + n * block].reshape(n, block)
    soft = lam[nx + n * block :].reshape(-1, n)
    lam_g = np.concatenate(
        [lam[:nx], np.vstack([dyn[1:], dyn[-1:]]).ravel(), np.hstack([soft[:, 1:], soft[:, -1:]]).ravel()]
    )
    return lam_g, _shift_layout(ocp, previous.lam_x, None)


def solve_continued(ocp: ParametricOcp, x0: np.ndarray, theta: np.ndarray, previous: OcpSolution) -> OcpSolution:
    """Solve at (x0, θ) from ``previous`` (the solution one control step earlier) shifted by one
    interval, primal-dual, then primal alone; if that fails, follow the system's homotopy from it. One start, no
    multi-start: the returned solution may not have converged (see :attr:`OcpSolution.converged`),
    and then the caller falls back to :func:`solve_ocp`."""
    x0 = np.asarray(x0, float)
    w0 = shifted_start(ocp, previous, x0)
    p = ocp.parameter_vector(x0, theta)
    # primal-dual first: on a turn of a mismatched plant it takes ~17 IPOPT iterations where the
    # primal start alone takes ~70 (0.2 against 1.6 s per step on the wheelbot)
    out, stats, elapsed = call_solver(ocp.warm_solver, ocp, p, w0, *shifted_multipliers(ocp, previous))
    iterations = int(stats.get("iter_count", -1))
    if stats.get("return_status") not in SUCCESS_STATUSES:
        out, stats, dt_cold = call_solver(ocp.solver, ocp, p, w0)
        iterations, elapsed = iterations + int(stats.get("iter_count", -1)), elapsed + dt_cold
    path = ocp.system.homotopy(theta)
    if stats.get("return_status") not in SUCCESS_STATUSES and len(path) > 1:
        out, stats, more, dt_path = solve_along(ocp, x0, path, w0)
        iterations, elapsed = iterations + more, elapsed + dt_path
    return _one_start(x0, theta, out, stats, iterations, elapsed)


def resolve_warm(ocp: ParametricOcp, base: OcpSolution, theta: np.ndarray, x0: np.ndarray | None = None) -> OcpSolution:
    """Re-solve from a neighbouring solution's primal-dual point at a new θ (and x0)."""
    x0 = base.x0 if x0 is None else np.asarray(x0, float)
    p = ocp.parameter_vector(x0, theta)
    out, stats, elapsed = call_solver(ocp.warm_solver, ocp, p, base.w, base.lam_g, base.lam_x)
    return _one_start(x0, theta, out, stats, int(stats.get("iter_count", -1)), elapsed)


def _one_start(
    x0: np.ndarray, theta: np.ndarray, out: dict, stats: dict, iterations: int, elapsed: float
) -> OcpSolution:
    """The solution of a single IPOPT start (or chain of warm-started solves) from its outputs."""
    status = str(stats.get("return_status", "unknown"))
    rec = StartRecord(-1, status, iterations, float(out["f"]), elapsed)
    return OcpSolution(
        x0,
        np.asarray(theta, float),
        np.asarray(out["x"]).ravel(),
        np.asarray(out["lam_g"]).ravel(),
        np.asarray(out["lam_x"]).ravel(),
        rec.cost,
        status,
        iterations,
        elapsed,
        1,
        [rec],
    )
