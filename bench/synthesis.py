"""Synthesis throughput and quality on this machine, measured in one run.

Prints: accepted samples per core-hour, solve-time percentiles of one OCP (all starts of a
sample, and one IPOPT start), mean starts per sample, the share of ok / degenerate / failed
samples, the finite-difference agreement rate, the scaling efficiency from 1 to 2 Ray workers
and where the time of a sample goes (IPOPT's own timers, sensitivities, the checks).

    .venv/bin/python bench/synthesis.py [--system cartpole] [--samples 80] [--check-fraction 0.25]
    .venv/bin/python bench/synthesis.py --system wheelbot   (smaller defaults: a sample takes seconds)
    .venv/bin/python bench/synthesis.py --sampling closed_loop --warm-start [--rollout-steps 40]
    .venv/bin/python bench/synthesis.py --solver fatrop [--no-compiled]   (job options: the system's otherwise)

With --warm-start (closed_loop) or --sampling task the later samples of a run continue the solve
before them; the run prints how many did and, of those the checks re-solved by the full multi-start, how
many the multi-start found a lower cost for (the continuation's worse optima).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # per-core rates: no BLAS threads in the driver either

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from services.dataset_store import Dataset
from services.synthesis import init_ray, run_synthesis
from workers.job import JobSpec
from workers.ocp import ParametricOcp
from workers.sample import worse_optimum
from workers.sensitivity import compute_sensitivities
from workers.solve import OcpSolution, call_nlp
from workers.systems import get_system, system_names


def _phase(
    root: Path, args: argparse.Namespace, name: str, samples: int, workers: int, check_fraction: float, seed: int
):
    shard_size = args.shard_size or get_system(args.system).benchmark.shard_size
    spec = JobSpec(
        args.system,
        samples,
        shard_size=shard_size,
        seed=seed,
        check_fraction=check_fraction,
        sampling=args.sampling,
        rollout_steps=args.rollout_steps,
        warm_start=args.warm_start,
        solver_options=_overrides(args),
    )
    t0 = time.perf_counter()
    progress = run_synthesis(name, spec, root / name, max_in_flight=workers)
    wall = time.perf_counter() - t0
    table = Dataset(root / name).read_table()
    return progress, wall, table


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    """The job's solver options from --solver and --compiled (the system's where not given)."""
    return {k: v for k, v in (("solver", args.solver), ("compiled", args.compiled)) if v is not None}


def _ipopt_split(system_name: str, n: int, overrides: dict[str, object]) -> dict[str, float]:
    """Mean per-sample wall time in the solver's timers over n cold multi-start solves, each start
    along the system's homotopy as :func:`workers.solve.solve_ocp` does it (every start, not
    stopping at agreement, no fallback), and of the sensitivity step of the best converged start."""
    system = get_system(system_name)
    ocp = ParametricOcp(system, system.ocp_settings.model_copy(update=overrides))
    rng = np.random.default_rng(99)
    keys = ("t_wall_nlp_hess_l", "t_wall_nlp_jac_g", "t_wall_nlp_grad_f", "t_wall_nlp_g", "t_wall_nlp_f")
    totals = dict.fromkeys((*keys, "t_wall_total", "iterations", "sensitivity"), 0.0)
    nominal = system.theta_nominal
    path = system.homotopy(nominal)
    for i in range(n):
        x0 = system.default_region.sample(rng)
        guesses = system.initial_guesses(
            x0,
            np.random.default_rng(i),
            system.ocp_settings.starts,
            lambda x, u: np.asarray(ocp.step(x, u, nominal)).ravel(),
        )
        best = None
        for u, xs in guesses:
            w0, lam = ocp.initial_point(x0, u, path[0], xs), None
            for k, theta in enumerate(path):
                res = call_nlp(ocp, ocp.parameter_vector(x0, theta), w0, lam, warm=k > 0, fallback=False)
                for key in keys:
                    totals[key] += res.stats.get(key, 0.0)
                totals["t_wall_total"] += res.time_s
                totals["iterations"] += max(res.iterations, 0)
                if not res.converged:
                    break
                w0, lam = res.w, (res.lam_g, res.lam_x)
            else:
                if best is None or res.cost < best[0]:
                    best = (res.cost, w0, *lam)
        if best is not None:
            sol = OcpSolution(x0, nominal, best[1], best[2], best[3], best[0], "Solve_Succeeded", 0, 0.0, 1)
            t0 = time.perf_counter()
            compute_sensitivities(ocp, sol)
            totals["sensitivity"] += time.perf_counter() - t0
    return {k: v / n for k, v in totals.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", choices=system_names(), default="cartpole")
    ap.add_argument("--samples", type=int, default=None, help="samples of the 1-worker phase (2-worker: twice)")
    ap.add_argument("--check-fraction", type=float, default=0.05, help="as in production (synth's default)")
    ap.add_argument("--fd-samples", type=int, default=None, help="samples of the all-checked agreement phase")
    ap.add_argument("--sampling", choices=("uniform", "closed_loop", "task"), default="uniform")
    ap.add_argument(
        "--rollout-steps",
        type=int,
        default=JobSpec.model_fields["rollout_steps"].default,
        help="closed_loop: steps per run",
    )
    ap.add_argument("--shard-size", type=int, default=None, help="default: the system's benchmark size")
    ap.add_argument("--warm-start", action="store_true", help="closed_loop: continue each run's solves")
    ap.add_argument("--solver", choices=("ipopt", "fatrop"), default=None, help="default: the system's")
    ap.add_argument(
        "--compiled",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="compiled NLP functions (default: the system's)",
    )
    args = ap.parse_args()
    name = args.system
    sizes = get_system(name).benchmark
    samples = args.samples or sizes.samples
    fd_samples = args.fd_samples or sizes.fd_samples
    init_ray(num_cpus=2)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        # warm both workers (process start, OCP build) so that neither timed phase pays for it
        _phase(root, args, "warmup", 4, 2, 0.0, seed=0)
        p1, wall1, _ = _phase(root, args, "one", samples, 1, args.check_fraction, seed=1)
        p2, wall2, table = _phase(root, args, "two", 2 * samples, 2, args.check_fraction, seed=1)
        _, _, checked = _phase(root, args, "fd", fd_samples, 2, 1.0, seed=3)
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
    split = _ipopt_split(name, sizes.split_samples, _overrides(args))
    settings = get_system(name).ocp_settings.model_copy(update=_overrides(args))
    target, versus, rate = sizes.target_rate, sizes.reference, sizes.reference_rate
    print(
        f"== paampc synthesis benchmark ({name}, N={settings.horizon}, dt={settings.dt} s, {settings.integrator}, "
        f"{settings.solver}{', compiled' if settings.compiled else ''}) =="
    )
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
        f"target >= {target:,.0f} accepted/core-hour: ratio {per_core_hour_2 / target:.2f}; "
        f"{versus}: x{per_core_hour_2 / rate:,.1f}"
    )
    print(
        f"solve time per sample (all starts): median {np.median(solve) * 1e3:.0f} ms, "
        f"p90 {np.percentile(solve, 90) * 1e3:.0f} ms; per start: median "
        f"{np.median(solve / starts) * 1e3:.0f} ms"
    )
    print(f"mean starts per sample: {starts.mean():.2f}")
    continued = np.array(table.column("continued").to_pylist())
    if continued.any():
        # the continuation's optima against the multi-start's, on every check of both phases
        both = [t for t in (table, checked) if t.num_rows]
        cost = np.concatenate([np.array(t.column("cost").to_pylist(), dtype=float) for t in both])
        multi = np.concatenate([np.array(t.column("multistart_cost").to_pylist(), dtype=float) for t in both])
        seen = np.isfinite(multi)
        worse = np.array([worse_optimum(c, m) for c, m in zip(cost[seen], multi[seen], strict=True)], dtype=bool)
        print(
            f"continued from the sample before: {continued.mean():.1%} of the samples; worse optimum than the "
            f"multi-start on {int(worse.sum())} of {int(seen.sum())} checked ({worse.mean() if seen.any() else 0:.1%})"
        )
    print("status shares: " + ", ".join(f"{k} {v:.1%}" for k, v in share.items()))
    solvers = table.column("solver").to_pylist()
    print("found by: " + ", ".join(f"{s} {solvers.count(s) / n:.1%}" for s in sorted(set(solvers))))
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
    n_split = sizes.split_samples
    print(
        f"where {settings.solver}'s time goes (mean per sample over {n_split}, all {settings.starts} starts, "
        f"{split['iterations']:.0f} iterations, {tot * 1e3:.0f} ms):"
    )
    for k in ("t_wall_nlp_hess_l", "t_wall_nlp_jac_g", "t_wall_nlp_g", "t_wall_nlp_grad_f", "t_wall_nlp_f"):
        print(f"  {k[7:]:<12} {split[k] * 1e3:7.1f} ms  {split[k] / tot:6.1%}")
    rest = tot - sum(split[k] for k in split if k.startswith("t_wall_nlp"))
    own = "ipopt+mumps" if settings.solver == "ipopt" else "fatrop"
    print(f"  {own:<12} {rest * 1e3:7.1f} ms  {rest / tot:6.1%}  (linear algebra, line search, overhead)")
    print(f"  then the sensitivity step of the best start: {split['sensitivity'] * 1e3:.0f} ms per sample")


if __name__ == "__main__":
    main()
