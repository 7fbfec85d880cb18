"""IPOPT against FATROP on the project's own OCPs: the same states, θ and starts in one run.

For each system and solver it prints, over the same states (the system's default region, θ_nom)
and the same starts (the system's initial guesses, each along its homotopy, every start run, no
early stop, no fallback):

- time per converged start, iterations per start, time per iteration, failed starts;
- the share of the time in the NLP's function evaluations (the solver's own timers);
- the best cost per state against IPOPT's: same / lower / higher at a relative 1e-6, and the
  median relative difference;
- the FD agreement of ∂u*/∂θ of each state's best solution (max. rel. error ≤ 1e-3 against
  central differences of warm-started re-solves with the same solver, as synthesis checks);
- the continued solve one OCP interval later (the state reached under u*_0, solved from the
  shifted solution, as along task runs): success, median time and iterations;
- the production multi-start (:func:`workers.solve.solve_ocp`: early stop once two starts
  agree, FATROP falling back to IPOPT where it fails): time per sample, starts, how many of
  its samples IPOPT's fallback found, and the mean kept cost against IPOPT's.

The solvers alternate per state (which goes first flips), so the 2 loaded cores' drift hits
both alike: the ratios are what counts. ``--jit`` adds each solver with its NLP functions
compiled (workers.compiled: C generated and compiled once per machine, loaded by every later
process).

    .venv/bin/python bench/solvers.py [--systems cartpole,wheelbot] [--states 12] [--fd-states 6] [--jit]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import time
from dataclasses import dataclass, field

import numpy as np

from workers.ocp import ParametricOcp
from workers.sample import FD_TOLERANCE
from workers.sensitivity import compute_sensitivities, finite_difference_check
from workers.solve import OcpSolution, call_nlp, solve_continued, solve_ocp
from workers.systems import get_system

EVAL_KEYS = ("t_wall_nlp_f", "t_wall_nlp_g", "t_wall_nlp_grad_f", "t_wall_nlp_jac_g", "t_wall_nlp_hess_l")
SAME = 1e-6


@dataclass
class Tally:
    """What one solver did over the run."""

    starts: int = 0
    converged: int = 0
    time_s: float = 0.0
    eval_s: float = 0.0
    iterations: list[int] = field(default_factory=list)
    best: dict[int, OcpSolution] = field(default_factory=dict)
    fd: list[float] = field(default_factory=list)
    cont_ok: int = 0
    cont_n: int = 0
    cont_time: list[float] = field(default_factory=list)
    cont_iter: list[int] = field(default_factory=list)
    cont_fallbacks: int = 0
    prod_time: list[float] = field(default_factory=list)
    prod_starts: list[int] = field(default_factory=list)
    prod_cost: dict[int, float] = field(default_factory=dict)
    prod_ok: int = 0
    prod_by_ipopt: int = 0


def chain(ocp: ParametricOcp, x0: np.ndarray, path: list[np.ndarray], w0: np.ndarray, tally: Tally):
    """One start along the homotopy without fallback (as :func:`workers.solve.solve_along`),
    with every call's evaluation time added to ``tally``; returns the last call's result."""
    res, iterations = None, 0
    for k, theta in enumerate(path):
        lam = None if res is None else (res.lam_g, res.lam_x)
        start = w0 if res is None else res.w
        res = call_nlp(ocp, ocp.parameter_vector(x0, theta), start, lam, warm=k > 0, fallback=False)
        iterations += max(res.iterations, 0)
        tally.time_s += res.time_s
        tally.eval_s += sum(float(res.stats.get(key, 0.0)) for key in EVAL_KEYS)
        if not res.converged:
            break
    tally.starts += 1
    tally.iterations.append(iterations)
    tally.converged += bool(res.converged)
    return res


def build(system, solver: str, jit: bool, ipopt_of: ParametricOcp | None = None) -> ParametricOcp:
    """The OCP with ``solver``, every solver built (with jit: compiled) before anything is timed;
    a FATROP OCP shares the IPOPT solvers (its fallback) of ``ipopt_of``, built alike."""
    ocp = ParametricOcp(system, system.ocp_settings.model_copy(update={"solver": solver, "compiled": jit}))
    names = ("fatrop_solver", "fatrop_warm_solver") if solver == "fatrop" else ("solver", "warm_solver")
    for name in names:
        getattr(ocp, name)
    if ipopt_of is not None:
        ocp.__dict__["solver"], ocp.__dict__["warm_solver"] = ipopt_of.solver, ipopt_of.warm_solver
    return ocp


def run_system(name: str, n_states: int, n_fd: int, jit: bool, seed: int) -> None:
    system = get_system(name)
    variants = [("ipopt", False), ("fatrop", False)] + ([("ipopt", True), ("fatrop", True)] if jit else [])
    labels = [f"{s}{'+jit' if j else ''}" for s, j in variants]
    ocps: dict[str, ParametricOcp] = {}
    for label, (solver, jit_on) in zip(labels, variants, strict=True):
        t0 = time.perf_counter()
        ocps[label] = build(system, solver, jit_on, ocps.get("ipopt+jit" if jit_on else "ipopt"))
        print(f"[{name}] built {label} in {time.perf_counter() - t0:.1f} s", flush=True)
    t0 = time.perf_counter()
    tallies = {label: Tally() for label in labels}
    theta = system.theta_nominal
    path = system.homotopy(theta)
    any_ocp = ocps["ipopt"]
    rng = np.random.default_rng(seed)
    states = [system.default_region.sample(rng) for _ in range(n_states)]
    for i, x0 in enumerate(states):
        guesses = system.initial_guesses(
            x0,
            np.random.default_rng([seed, i]),
            system.ocp_settings.starts,
            lambda x, u: np.asarray(any_ocp.step(x, u, theta)).ravel(),
        )
        order = labels if i % 2 == 0 else labels[::-1]
        for u_guess, x_guess in guesses:
            w0 = any_ocp.initial_point(x0, u_guess, path[0], x_guess)
            for label in order:
                res = chain(ocps[label], x0, path, w0, tallies[label])
                best = tallies[label].best.get(i)
                if res.converged and np.isfinite(res.cost) and (best is None or res.cost < best.cost):
                    tallies[label].best[i] = OcpSolution(
                        x0, theta, res.w, res.lam_g, res.lam_x, res.cost, res.status, 0, 0.0, 1, [], res.solver
                    )
        # one OCP interval later along the run, from the state IPOPT's (else the first) optimum reaches
        ref = tallies["ipopt"].best.get(i) or next((t.best[i] for t in tallies.values() if i in t.best), None)
        if ref is not None:
            x1 = np.asarray(any_ocp.step(x0, any_ocp.layout.split(ref.w)[1][0], theta)).ravel()
            for label in order:
                prev = tallies[label].best.get(i)
                if prev is None:
                    continue
                t = tallies[label]
                sol = solve_continued(ocps[label], x1, theta, prev)
                t.cont_n += 1
                t.cont_ok += sol.converged
                t.cont_time.append(sol.solve_time_s)
                t.cont_iter.append(sol.iterations)
                t.cont_fallbacks += sol.fallbacks
        # the production multi-start (early stop, fallback)
        for label in order:
            t = tallies[label]
            sol = solve_ocp(ocps[label], x0, theta, seed=i)
            t.prod_time.append(sol.solve_time_s)
            t.prod_starts.append(sol.starts_used)
            if sol.converged:
                t.prod_ok += 1
                t.prod_cost[i] = sol.cost
                t.prod_by_ipopt += sol.solver == "ipopt" and label.startswith("fatrop")
        print(f"[{name}] state {i + 1}/{n_states} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    for label in labels:
        t = tallies[label]
        for i in sorted(t.best)[:n_fd]:
            sol = t.best[i]
            sens = compute_sensitivities(ocps[label], sol)
            if sens.regular:
                t.fd.append(finite_difference_check(ocps[label], sol, sens.du_dtheta).max_rel_error)
    report(name, system, labels, tallies, n_states)


def report(name: str, system, labels: list[str], tallies: dict[str, Tally], n_states: int) -> None:
    base = tallies["ipopt"]
    st = system.ocp_settings
    print(
        f"\n== {name}: {n_states} states × {st.starts} starts, θ_nom, N={st.horizon}, {st.integrator}, "
        f"tol {st.ipopt_tol:g}, max_iter {st.max_iter} =="
    )
    head = (
        f"{'solver':<11}{'conv/starts':>12}{'ms/conv.start':>14}{'iter/start':>11}{'ms/iter':>9}{'eval%':>7}"
        f"{'same/lower/higher':>19}{'med.rel':>10}{'FD ok':>8}"
    )
    print(head)
    for label in labels:
        t = tallies[label]
        its = np.array(t.iterations, dtype=float)
        per_conv = t.time_s / max(t.converged, 1) * 1e3
        per_iter = t.time_s / max(its.sum(), 1) * 1e3
        common = [i for i in t.best if i in base.best]
        rel = np.array([(t.best[i].cost - base.best[i].cost) / abs(base.best[i].cost) for i in common])
        same, lower, higher = (int(np.sum(np.abs(rel) <= SAME)), int(np.sum(rel < -SAME)), int(np.sum(rel > SAME)))
        med = float(np.median(rel)) if rel.size else float("nan")
        fd = np.array(t.fd)
        fd_ok = f"{int(np.sum(fd <= FD_TOLERANCE))}/{fd.size}"
        print(
            f"{label:<11}{f'{t.converged}/{t.starts}':>12}{per_conv:>14.1f}{np.mean(its):>11.1f}{per_iter:>9.2f}"
            f"{t.eval_s / max(t.time_s, 1e-12):>7.0%}{f'{same}/{lower}/{higher}':>19}{med:>10.1e}{fd_ok:>8}"
        )
    print(f"{'':<11}{'continued one interval later':>40}   {'production multi-start (early stop, fallback)':>40}")
    print(
        f"{'solver':<11}{'ok':>8}{'med ms':>9}{'med iter':>9}{'fallbk':>8}   "
        f"{'ok':>6}{'ms/sample':>10}{'starts':>8}{'by ipopt':>9}{'mean cost vs ipopt':>20}{'speed-up':>9}"
    )
    base_ms = float(np.mean(base.prod_time)) * 1e3
    for label in labels:
        t = tallies[label]
        common = [i for i in t.prod_cost if i in base.prod_cost]
        mean_rel = (
            (np.mean([t.prod_cost[i] for i in common]) - np.mean([base.prod_cost[i] for i in common]))
            / abs(np.mean([base.prod_cost[i] for i in common]))
            if common
            else float("nan")
        )
        ms = float(np.mean(t.prod_time)) * 1e3
        cont_ms = float(np.median(t.cont_time)) * 1e3 if t.cont_time else float("nan")
        cont_it = float(np.median(t.cont_iter)) if t.cont_iter else float("nan")
        print(
            f"{label:<11}{f'{t.cont_ok}/{t.cont_n}':>8}{cont_ms:>9.1f}{cont_it:>9.0f}{t.cont_fallbacks:>8}   "
            f"{f'{t.prod_ok}/{n_states}':>6}{ms:>10.1f}{np.mean(t.prod_starts):>8.2f}{t.prod_by_ipopt:>9}"
            f"{mean_rel:>+20.2e}{base_ms / ms:>8.2f}x"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="cartpole,wheelbot")
    ap.add_argument("--states", type=int, default=12, help="states per system")
    ap.add_argument("--fd-states", type=int, default=6, help="best solutions per solver checked by FD")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jit", action="store_true", help="also each solver with compiled NLP functions")
    args = ap.parse_args()
    for name in args.systems.split(","):
        run_system(name, args.states, args.fd_states, args.jit, args.seed)


if __name__ == "__main__":
    main()
