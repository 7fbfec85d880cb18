"""Synthesis throughput and quality on this machine, measured in one run.

Prints: accepted samples per core-hour, solve-time percentiles of one OCP (all starts of a
sample, and one IPOPT start), mean starts per sample, the share of ok / degenerate / failed
samples, the finite-difference agreement rate, the scaling efficiency from 1 to 2 Ray workers
and where the time of a sample goes (IPOPT's own timers, sensitivities, the checks).

    .venv/bin/python bench/synthesis.py [--samples 80] [--check-fraction 0.25]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from services.dataset_store import Dataset
from services.synthesis import SynthesisSpec, init_ray, run_synthesis
from workers.ocp import ParametricOcp
from workers.systems import get_system


def _phase(root: Path, name: str, samples: int, workers: int, check_fraction: float, seed: int):
    spec = SynthesisSpec(name, "cartpole", samples, shard_size=10, seed=seed, check_fraction=check_fraction)
    t0 = time.perf_counter()
    progress = run_synthesis(spec, root / name, max_in_flight=workers)
    wall = time.perf_counter() - t0
    table = Dataset(root / name).read_table()
    return progress, wall, table


def _ipopt_split(n: int) -> dict[str, float]:
    """Mean per-sample wall time in IPOPT's timers over n cold multi-start solves."""
    system = get_system("cartpole")
    ocp = ParametricOcp(system)
    rng = np.random.default_rng(99)
    keys = ("t_wall_nlp_hess_l", "t_wall_nlp_jac_g", "t_wall_nlp_grad_f", "t_wall_nlp_g", "t_wall_nlp_f")
    totals = dict.fromkeys((*keys, "t_wall_total", "iterations"), 0.0)
    for i in range(n):
        x0 = system.default_region.sample(rng)
        guesses = system.initial_guesses(
            x0,
            np.random.default_rng(i),
            system.ocp_settings.starts,
            lambda x, u: np.asarray(ocp.step(x, u, system.theta_nominal)).ravel(),
        )
        for u, xs in guesses:
            p = ocp.parameter_vector(x0, system.theta_nominal)
            w0 = ocp.initial_point(x0, u, system.theta_nominal, xs)
            t0 = time.perf_counter()
            ocp.solver(x0=w0, p=p, lbx=ocp.lbw, ubx=ocp.ubw, lbg=ocp.lbg, ubg=ocp.ubg)
            elapsed = time.perf_counter() - t0
            st = ocp.solver.stats()
            for k in keys:
                totals[k] += st.get(k, 0.0)
            totals["t_wall_total"] += elapsed
            totals["iterations"] += st.get("iter_count", 0)
    return {k: v / n for k, v in totals.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=80, help="samples of the 1-worker phase (2-worker: twice)")
    ap.add_argument("--check-fraction", type=float, default=0.05, help="as in production (synth's default)")
    ap.add_argument("--fd-samples", type=int, default=60, help="samples of the all-checked agreement phase")
    args = ap.parse_args()
    init_ray(num_cpus=2)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        # warm both workers (process start, OCP build) so that neither timed phase pays for it
        _phase(root, "warmup", 4, 2, 0.0, seed=0)
        p1, wall1, _ = _phase(root, "one", args.samples, 1, args.check_fraction, seed=1)
        p2, wall2, table = _phase(root, "two", 2 * args.samples, 2, args.check_fraction, seed=1)
        _, _, checked = _phase(root, "fd", args.fd_samples, 2, 1.0, seed=3)
    status = table.column("status").to_pylist()
    n = len(status)
    share = {s: status.count(s) / n for s in ("ok", "degenerate", "infeasible", "failed")}
    solve = np.array(table.column("solve_time_s").to_pylist())
    starts = np.array(table.column("starts_used").to_pylist())
    sens = np.array(table.column("sensitivity_time_s").to_pylist())
    checked = pc.filter(checked, pc.equal(checked.column("fd_checked"), True))
    fd = np.array(checked.column("fd_max_rel_error").to_pylist(), dtype=float)
    thr1 = p1.accepted / wall1  # accepted samples per second on 1 core
    thr2 = p2.accepted / wall2
    per_core_hour_1 = thr1 * 3600
    per_core_hour_2 = thr2 * 3600 / 2
    split = _ipopt_split(10)
    print("== paampc synthesis benchmark (cartpole, N=40, dt=0.1 s) ==")
    print(
        f"1 worker : {p1.samples_done} samples in {wall1:.1f} s, {p1.accepted} accepted "
        f"-> {per_core_hour_1:,.0f} accepted samples per core-hour"
    )
    print(
        f"2 workers: {p2.samples_done} samples in {wall2:.1f} s, {p2.accepted} accepted "
        f"-> {per_core_hour_2:,.0f} accepted samples per core-hour"
    )
    print(f"scaling efficiency 1 -> 2 workers: {thr2 / thr1 / 2:.2f}  (target >= 0.85)")
    print(
        f"target >= 10,000 accepted/core-hour: ratio {per_core_hour_2 / 10000:.2f}; "
        f"predecessor's ~10/core-hour: x{per_core_hour_2 / 10:,.0f}"
    )
    print(
        f"solve time per sample (all starts): median {np.median(solve) * 1e3:.0f} ms, "
        f"p90 {np.percentile(solve, 90) * 1e3:.0f} ms; per start: median "
        f"{np.median(solve / starts) * 1e3:.0f} ms"
    )
    print(f"mean starts per sample: {starts.mean():.2f}")
    print("status shares: " + ", ".join(f"{k} {v:.1%}" for k, v in share.items()))
    if fd.size:
        print(
            f"finite-difference agreement (max rel. error <= 1e-3): {np.mean(fd <= 1e-3):.1%} "
            f"of {fd.size} checked ok samples; worst {np.max(fd):.1e}"
        )
    print(
        f"sensitivity step per sample: median {np.median(sens) * 1e3:.1f} ms "
        f"({np.median(sens) / np.median(solve):.1%} of the solve)"
    )
    tot = split["t_wall_total"]
    print(
        f"where IPOPT's time goes (mean per sample over 10, {split['iterations']:.0f} iterations, {tot * 1e3:.0f} ms):"
    )
    for k in ("t_wall_nlp_hess_l", "t_wall_nlp_jac_g", "t_wall_nlp_g", "t_wall_nlp_grad_f", "t_wall_nlp_f"):
        print(f"  {k[7:]:<12} {split[k] * 1e3:7.1f} ms  {split[k] / tot:6.1%}")
    rest = tot - sum(split[k] for k in split if k.startswith("t_wall_nlp"))
    print(f"  {'ipopt+mumps':<12} {rest * 1e3:7.1f} ms  {rest / tot:6.1%}  (linear algebra, line search, overhead)")


if __name__ == "__main__":
    main()
