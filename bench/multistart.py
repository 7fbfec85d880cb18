"""Fewer wasted iterations in a cold sample: how many starts keep the optimum, and how large the
homotopy's steps should be. The same states and starts for every variant, in one run.

A cold sample (:func:`workers.solve.solve_ocp`) runs up to ``OcpSettings.starts`` initial guesses,
each along the system's homotopy (:meth:`System.homotopy`), and stops once two starts agree on the
best cost. For each system this bench runs ``--starts`` guesses on every state (the system's
default region, θ_nom, its default solver, compiled, no fallback) and prints:

- **starts**: for k = 1 … K, the share of states whose best of the first k starts is the best of
  all K (same at the multi-start's ``agree_tol``; within 0.1 %), the mean excess cost over it, and
  the time per sample; and the same for the production rule (at most ``starts``, stop once
  ``min_agreeing`` agree), read off the same solves;
- **homotopy steps** (systems with a homotopy): from each start's first, easiest solve, the rest
  of the way to θ by the system's steps (``fixed``), in one step (``direct``), with every second
  point left out (``coarser``), in steps of half the size (``finer``) and by a step-size rule
  (``adaptive``: the first try goes all the way, a failed step is halved, down to 1/16 of the
  way, and a step that converged doubles). Per variant: the
  starts that reach θ, the iterations and time after the first solve, and the cost at θ against
  ``fixed``'s (same / lower / higher at ``agree_tol``).

    .venv/bin/python bench/multistart.py [--systems cartpole,wheelbot] [--states 20] [--starts 6]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import itertools
import time
from dataclasses import dataclass

import numpy as np

from workers.ocp import ParametricOcp
from workers.solve import NlpResult, call_nlp, costs_agree
from workers.systems import get_system

VARIANTS = ("fixed", "direct", "coarser", "finer", "adaptive")
MIN_STEP = 1 / 16
"""The adaptive rule's smallest step, as a share of the way from the first θ to the last."""


@dataclass
class Leg:
    """One start's way from its first solve to θ."""

    converged: bool
    cost: float
    iterations: int
    time_s: float


def warm(ocp: ParametricOcp, x0: np.ndarray, theta: np.ndarray, res: NlpResult) -> NlpResult:
    return call_nlp(ocp, ocp.parameter_vector(x0, theta), res.w, (res.lam_g, res.lam_x), warm=True, fallback=False)


def along(ocp: ParametricOcp, x0: np.ndarray, path: list[np.ndarray], first: NlpResult) -> Leg:
    """Warm-started solves along path[1:] from ``first`` (the solve at path[0]); stops at a failure."""
    res, iterations, elapsed = first, 0, 0.0
    for theta in path[1:]:
        res = warm(ocp, x0, theta, res)
        iterations, elapsed = iterations + max(res.iterations, 0), elapsed + res.time_s
        if not res.converged:
            break
    return Leg(res.converged, res.cost, iterations, elapsed)


def adaptive(ocp: ParametricOcp, x0: np.ndarray, start: np.ndarray, goal: np.ndarray, first: NlpResult) -> Leg:
    """The step-size rule on the line from ``start`` to ``goal``: all the way first, a failed step
    halved (from the last converged point) down to :data:`MIN_STEP`, a converged one doubled."""
    res, done, step, iterations, elapsed = first, 0.0, 1.0, 0, 0.0
    while done < 1.0:
        to = min(1.0, done + step)
        trial = warm(ocp, x0, start + to * (goal - start), res)
        iterations, elapsed = iterations + max(trial.iterations, 0), elapsed + trial.time_s
        if trial.converged:
            res, done, step = trial, to, 2 * step
        elif step / 2 < MIN_STEP:
            return Leg(False, trial.cost, iterations, elapsed)
        else:
            step /= 2
    return Leg(True, res.cost, iterations, elapsed)


def finer(path: list[np.ndarray]) -> list[np.ndarray]:
    """The path with the midpoint of every step inserted."""
    out = [path[0]]
    for a, b in itertools.pairwise(path):
        out += [(a + b) / 2, b]
    return out


def coarser(path: list[np.ndarray]) -> list[np.ndarray]:
    """The path with every second intermediate point left out."""
    return [*path[:-1:2], path[-1]]


def run_system(name: str, n_states: int, n_starts: int, seed: int) -> None:
    system = get_system(name)
    ocp = ParametricOcp(system, system.ocp_settings)
    st = ocp.settings
    theta = system.theta_nominal
    path = system.homotopy(theta)
    variants = VARIANTS if len(path) > 1 else ("fixed",)
    rng = np.random.default_rng(seed)
    # per variant and state: each start's (converged, cost, time of its first solve and its way to θ)
    starts: dict[str, list[list[tuple[bool, float, float]]]] = {v: [] for v in variants}
    legs: dict[str, list[Leg]] = {v: [] for v in variants}
    first_iterations: list[int] = []
    t0 = time.perf_counter()
    for i in range(n_states):
        x0 = system.default_region.sample(rng)
        guesses = system.initial_guesses(
            x0, np.random.default_rng([seed, i]), n_starts, lambda x, u: np.asarray(ocp.step(x, u, theta)).ravel()
        )
        steps = {"fixed": path, "direct": [path[0], path[-1]], "coarser": coarser(path), "finer": finer(path)}
        rows: dict[str, list[tuple[bool, float, float]]] = {v: [] for v in variants}
        for u_guess, x_guess in guesses:
            w0 = ocp.initial_point(x0, u_guess, path[0], x_guess)
            first = call_nlp(ocp, ocp.parameter_vector(x0, path[0]), w0, fallback=False)
            first_iterations.append(max(first.iterations, 0))
            for v in variants:
                if not first.converged:
                    rows[v].append((False, np.inf, first.time_s))
                    continue
                if len(path) == 1:
                    leg = Leg(True, first.cost, 0, 0.0)
                elif v == "adaptive":
                    leg = adaptive(ocp, x0, path[0], path[-1], first)
                else:
                    leg = along(ocp, x0, steps[v], first)
                legs[v].append(leg)
                rows[v].append((leg.converged, leg.cost if leg.converged else np.inf, first.time_s + leg.time_s))
        for v in variants:
            starts[v].append(rows[v])
        print(f"[{name}] state {i + 1}/{n_states} ({time.perf_counter() - t0:.0f} s)", flush=True)
    report_starts(name, st.starts, st.min_agreeing, st.agree_tol, starts)
    if len(variants) > 1:
        report_homotopy(name, legs, first_iterations, st.agree_tol)


def report_starts(name: str, default: int, min_agreeing: int, tol: float, starts: dict[str, list[list[tuple]]]) -> None:
    """Per variant of the homotopy and k starts: the share of states whose best of the first k is
    the best any variant's start found (same at ``tol``), the mean excess cost over it where one
    of the k converged, and the time per sample."""
    n_states = len(next(iter(starts.values())))
    n_starts = max(len(row) for rows in starts.values() for row in rows)
    best_all = [min(c for rows in starts.values() for _, c, _ in rows[i]) for i in range(n_states)]
    solved = [i for i in range(n_states) if np.isfinite(best_all[i])]
    print(f"\n== {name}: {len(solved)} of {n_states} states with a converged start, {n_starts} starts each ==")
    print("the best of all the starts found: same share / mean excess where one converged / time per sample")
    print("| starts | " + " | ".join(starts) + " |")
    print("|---|" + "---|" * len(starts))
    for k in range(1, n_starts + 1):
        cells = []
        for rows in starts.values():
            best_k = [min(c for _, c, _ in rows[i][:k]) for i in solved]
            ref = [best_all[i] for i in solved]
            same_k = np.mean([costs_agree(b, a, tol) for b, a in zip(best_k, ref, strict=True)])
            excess = [(b - a) / max(1.0, abs(a)) for b, a in zip(best_k, ref, strict=True) if np.isfinite(b)]
            t = np.mean([sum(tt for _, _, tt in row[:k]) for row in rows])
            cells.append(f"{same_k:.0%} / {np.mean(excess):+.2%} / {t * 1e3:.0f} ms")
        print(f"| {k}{' (default)' if k == default else ''} | " + " | ".join(cells) + " |")
    # the production rule on the same solves: at most `default` starts, stop once min_agreeing agree
    for v, rows in starts.items():
        used, kept, times = [], [], []
        for row in rows:
            best, k = np.inf, 0
            for k, (ok, c, _) in enumerate(row[:default], start=1):
                best = min(best, c)
                if ok and sum(costs_agree(cc, best, tol) for o, cc, _ in row[:k] if o) >= min_agreeing:
                    break
            used.append(k)
            kept.append(best)
            times.append(sum(tt for _, _, tt in row[:k]))
        share = np.mean([costs_agree(kept[i], best_all[i], tol) for i in solved])
        print(
            f"production rule, {v} (≤ {default} starts, stop once {min_agreeing} agree): {np.mean(used):.2f} starts, "
            f"the best of all {share:.0%}, {np.mean(times) * 1e3:.0f} ms per sample"
        )


def report_homotopy(name: str, legs: dict[str, list[Leg]], first_iterations: list[int], tol: float) -> None:
    fixed = legs["fixed"]
    print(
        f"\n== {name}: homotopy steps, {len(fixed)} starts whose first solve converged "
        f"(the first solve of all {len(first_iterations)} starts: "
        f"{np.mean(first_iterations):.0f} iterations on average) =="
    )
    print("| steps | reached θ | iterations after the first solve | time | cost vs fixed: same / lower / higher |")
    print("|---|---|---|---|---|")
    for v, out in legs.items():
        both = [(a, b) for a, b in zip(out, fixed, strict=True) if a.converged and b.converged]
        lower = sum(a.cost < b.cost and not costs_agree(a.cost, b.cost, tol) for a, b in both)
        higher = sum(a.cost > b.cost and not costs_agree(a.cost, b.cost, tol) for a, b in both)
        vs = "" if v == "fixed" else f"{len(both) - lower - higher} / {lower} / {higher}"
        print(
            f"| {v} | {sum(x.converged for x in out)}/{len(out)} | {np.mean([x.iterations for x in out]):.1f} "
            f"| {np.mean([x.time_s for x in out]) * 1e3:.0f} ms | {vs} |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", default="cartpole,wheelbot")
    ap.add_argument("--states", type=int, default=20, help="states per system")
    ap.add_argument("--starts", type=int, default=6, help="starts per state (K)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for name in args.systems.split(","):
        run_system(name, args.states, args.starts, args.seed)


if __name__ == "__main__":
    main()
