"""Multi-start solution of the parametric OCP with IPOPT or FATROP (``OcpSettings.solver``).

Every NLP call goes through :func:`call_nlp`: with ``solver`` fatrop it solves the stage-order
NLP (:class:`workers.ocp.StagewiseNlp`) and maps the primal-dual solution back to the OCP's
layout. IPOPT is the fallback: the multi-start runs IPOPT's starts only where none of FATROP's
converged (a failed start costs FATROP's and IPOPT's time if each start falls back on its own:
on the cartpole a third of the starts fail, and the multi-start was 0.8× IPOPT's speed that
way, bench/solvers.py); a single warm-started call (continuation, re-solves) repeats a failed
FATROP call with IPOPT from the same start. Every solution names the solver that found it."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from workers.ocp import ParametricOcp

SUCCESS_STATUSES = frozenset({"Solve_Succeeded"})
"""Return statuses accepted as a converged local optimum (``Solved_To_Acceptable_Level``
is not: its loose tolerance would corrupt the active set the sensitivities are read from). A
FATROP success is recorded as ``Solve_Succeeded`` too, a FATROP failure as ``fatrop_`` and its
return flag."""


@dataclass
class StartRecord:
    """What one start of the multi-start did."""

    guess: int
    return_status: str
    iterations: int
    cost: float
    solve_time_s: float
    solver: str = "ipopt"
    """The solver of the start's last NLP call (ipopt after a FATROP fallback)."""
    fallbacks: int = 0
    """IPOPT's calls (or starts) of this start made because FATROP had failed."""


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
    solver: str = "ipopt"
    """The solver that found this solution (``ipopt`` where ``fatrop`` fell back)."""

    @property
    def converged(self) -> bool:
        return self.return_status in SUCCESS_STATUSES

    @property
    def fallbacks(self) -> int:
        """IPOPT's calls or starts made because FATROP had failed, over all starts."""
        return sum(r.fallbacks for r in self.starts)


@dataclass
class NlpResult:
    """One NLP call's primal-dual solution in the OCP's layout, and how it was found."""

    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    cost: float
    status: str
    iterations: int
    time_s: float
    solver: str
    fallbacks: int = 0
    stats: dict = field(default_factory=dict)
    """The last solver's own statistics (timers, counts)."""

    @property
    def converged(self) -> bool:
        return self.status in SUCCESS_STATUSES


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


def _ipopt(
    ocp: ParametricOcp, p: np.ndarray, w0: np.ndarray, lam=None, warm: bool = False, capped: bool = False
) -> NlpResult:
    solver = ocp.continued_solver if capped else ocp.warm_solver if warm else ocp.solver
    out, stats, elapsed = call_solver(solver, ocp, p, w0, *(lam if lam is not None else (None, None)))
    return NlpResult(
        np.asarray(out["x"]).ravel(),
        np.asarray(out["lam_g"]).ravel(),
        np.asarray(out["lam_x"]).ravel(),
        float(out["f"]),
        str(stats.get("return_status", "unknown")),
        int(stats.get("iter_count", -1)),
        elapsed,
        "ipopt",
        stats=stats,
    )


def _fatrop(ocp: ParametricOcp, p: np.ndarray, w0: np.ndarray, warm: bool = False, capped: bool = False) -> NlpResult:
    """One FATROP call on the stage-order NLP (a primal start only: CasADi passes FATROP no
    multipliers), its solution mapped back to the OCP's layout."""
    nlp = ocp.stagewise
    solver = ocp.fatrop_continued_solver if capped else ocp.fatrop_warm_solver if warm else ocp.fatrop_solver
    t0 = time.perf_counter()
    out = solver(x0=nlp.to_stage(w0), p=p, **nlp.bounds())
    elapsed = time.perf_counter() - t0
    stats = solver.stats()
    w, lam_g, lam_x = nlp.from_stage(out["x"], out["lam_g"], out["lam_x"])
    cost = float(out["f"])
    ok = bool(stats.get("success")) and np.isfinite(cost) and np.all(np.isfinite(w))
    flag = stats.get("fatrop", {}).get("return_flag", stats.get("return_status"))
    status = "Solve_Succeeded" if ok else f"fatrop_{flag}"
    return NlpResult(w, lam_g, lam_x, cost, status, int(stats.get("iter_count", -1)), elapsed, "fatrop", stats=stats)


def call_nlp(
    ocp: ParametricOcp,
    p: np.ndarray,
    w0: np.ndarray,
    lam=None,
    warm: bool = False,
    fallback: bool = True,
    solver: str | None = None,
    capped: bool = False,
) -> NlpResult:
    """One NLP call at p from the primal start w0 (and, warm, the multipliers lam = (lam_g,
    lam_x), which IPOPT uses) with ``solver`` (default: the OCP's); a FATROP call that fails is
    repeated by IPOPT from the same start unless ``fallback`` is False, its iterations and time
    added to the result. ``capped``: a warm call with ``continued_max_iter`` iterations."""
    if (solver or ocp.settings.solver) == "fatrop":
        try:
            first = _fatrop(ocp, p, w0, warm, capped)
        except RuntimeError as exc:  # a structure FATROP rejects, an evaluation error
            zeros_g, zeros_w = np.zeros(ocp.n_g), np.zeros(ocp.layout.n_w)
            first = NlpResult(w0, zeros_g, zeros_w, float("nan"), f"fatrop_{exc}"[:80], 0, 0.0, "fatrop")
        if first.converged or not fallback:
            return first
        fallback = _ipopt(ocp, p, w0, lam, warm, capped)
        fallback.iterations += max(first.iterations, 0)
        fallback.time_s += first.time_s
        fallback.fallbacks = 1
        return fallback
    return _ipopt(ocp, p, w0, lam, warm, capped)


def solve_along(
    ocp: ParametricOcp,
    x0: np.ndarray,
    path: list[np.ndarray],
    w0: np.ndarray,
    fallback: bool = True,
    solver: str | None = None,
) -> NlpResult:
    """Cold solve at path[0] from the primal start w0, then warm-started solves along the rest
    of the path (a homotopy whose last θ is the one wanted); stops at the first failure.

    Returns the last solve made, with the iterations, time and fallbacks of all of them."""
    res = call_nlp(ocp, ocp.parameter_vector(x0, path[0]), w0, fallback=fallback, solver=solver)
    iterations, elapsed, fallbacks = res.iterations, res.time_s, res.fallbacks
    for theta_k in path[1:]:
        if not res.converged:
            break
        lam = (res.lam_g, res.lam_x)
        p = ocp.parameter_vector(x0, theta_k)
        res = call_nlp(ocp, p, res.w, lam, warm=True, fallback=fallback, solver=solver)
        iterations, elapsed, fallbacks = iterations + res.iterations, elapsed + res.time_s, fallbacks + res.fallbacks
    res.iterations, res.time_s, res.fallbacks = iterations, elapsed, fallbacks
    return res


def costs_agree(cost: float, best: float, tol: float) -> bool:
    """Whether a start's ``cost`` is ``best``'s within the relative ``tol`` (absolute below |best| = 1):
    the rule by which the multi-start's starts agree (OcpSettings.agree_tol)."""
    return abs(cost - best) <= tol * max(1.0, abs(best))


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
    early once ``min_agreeing`` converged starts reach the best cost within ``agree_tol``. With
    FATROP, where none of its starts converged, IPOPT runs the same starts (the fallback).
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
    best: NlpResult | None = None
    last: NlpResult | None = None
    t_all = time.perf_counter()
    path = ocp.system.homotopy(theta)
    for solver in (st.solver, "ipopt") if st.solver == "fatrop" else (st.solver,):
        for i, (u_guess, x_guess) in enumerate(guesses):
            w0 = ocp.initial_point(x0, u_guess, path[0], x_guess)
            last = solve_along(ocp, x0, path, w0, fallback=False, solver=solver)
            fell_back = int(solver != st.solver)
            records.append(StartRecord(i, last.status, last.iterations, last.cost, last.time_s, solver, fell_back))
            if last.converged and np.isfinite(last.cost) and (best is None or last.cost < best.cost):
                best = last
            if best is not None:
                ok_costs = [r.cost for r in records if r.return_status in SUCCESS_STATUSES]
                agreeing = sum(costs_agree(c, best.cost, st.agree_tol) for c in ok_costs)
                if agreeing >= st.min_agreeing:
                    break
        if best is not None:
            break
    total = time.perf_counter() - t_all
    # without a converged start keep the last start's point, so the failure can be inspected
    kept = best if best is not None else last
    return OcpSolution(
        np.asarray(x0, float),
        np.asarray(theta, float),
        kept.w,  # type: ignore[union-attr]
        kept.lam_g,  # type: ignore[union-attr]
        kept.lam_x,  # type: ignore[union-attr]
        kept.cost,  # type: ignore[union-attr]
        kept.status,  # type: ignore[union-attr]
        sum(r.iterations for r in records),
        total,
        len(records),
        records,
        kept.solver,  # type: ignore[union-attr]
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
    interval. One start, no multi-start, tried in turn until one converges: warm from the shifted
    primal-dual point (FATROP takes the primal point only, and IPOPT repeats a failed FATROP call
    from the primal-dual point); the system's homotopy from the shifted start; the shifted primal
    start alone, cold. The returned solution may not have converged (see
    :attr:`OcpSolution.converged`), and then the caller falls back to :func:`solve_ocp`.

    The homotopy comes before the cold start: on the wheelbot's turns, where the warm start
    failed, the cold start from the same point failed too (7 of 7, 44 % of a task run's
    solver time) and the homotopy converged; 1.53× less CPU on such runs (docs/synthesis.md,
    "Continuation")."""
    x0 = np.asarray(x0, float)
    w0 = shifted_start(ocp, previous, x0)
    p = ocp.parameter_vector(x0, theta)
    path = ocp.system.homotopy(theta)
    attempts = [
        # primal-dual first: on a turn of a mismatched plant IPOPT takes ~17 iterations where the
        # primal start alone takes ~70 (0.2 against 1.6 s per step on the wheelbot)
        lambda: call_nlp(ocp, p, w0, shifted_multipliers(ocp, previous), warm=True, capped=True),
        (lambda: solve_along(ocp, x0, path, w0)) if len(path) > 1 else None,
        lambda: call_nlp(ocp, p, w0),
    ]
    iterations, elapsed, fallbacks = 0, 0.0, 0
    for attempt in filter(None, attempts):
        res = attempt()
        iterations, elapsed, fallbacks = iterations + res.iterations, elapsed + res.time_s, fallbacks + res.fallbacks
        if res.converged:
            break
    res.iterations, res.time_s, res.fallbacks = iterations, elapsed, fallbacks
    return _one_start(x0, theta, res)


def resolve_warm(ocp: ParametricOcp, base: OcpSolution, theta: np.ndarray, x0: np.ndarray | None = None) -> OcpSolution:
    """Re-solve from a neighbouring solution's primal-dual point at a new θ (and x0)."""
    x0 = base.x0 if x0 is None else np.asarray(x0, float)
    res = call_nlp(ocp, ocp.parameter_vector(x0, theta), base.w, (base.lam_g, base.lam_x), warm=True)
    return _one_start(x0, theta, res)


def _one_start(x0: np.ndarray, theta: np.ndarray, res: NlpResult) -> OcpSolution:
    """The solution of a single start (or chain of warm-started solves) from its last call."""
    rec = StartRecord(-1, res.status, res.iterations, res.cost, res.time_s, res.solver, res.fallbacks)
    return OcpSolution(
        x0,
        np.asarray(theta, float),
        res.w,
        res.lam_g,
        res.lam_x,
        res.cost,
        res.status,
        res.iterations,
        res.time_s,
        1,
        [rec],
        res.solver,
    )
