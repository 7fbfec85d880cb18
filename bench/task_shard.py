"""One synthesis shard in this process, timed in CPU seconds, its rows kept: for before/after
comparisons of the solver path on the same samples (docs/synthesis.md, "Continuation").

    OMP_NUM_THREADS=1 .venv/bin/python bench/task_shard.py --system wheelbot --samples 60 --seed 7 \
        --rollout-steps 120 --json after-7.json
    (cd /tmp/base && OMP_NUM_THREADS=1 PYTHONPATH=/tmp/base /work/main/.venv/bin/python \
        /tmp/base/bench/task_shard.py ... --json before-7.json)      # a worktree of the old commit
    .venv/bin/python bench/task_shard.py --compare before-7.json after-7.json

``--option continued_max_iter=20`` runs the same shard with a setting overridden, for an A/B in one
tree. A run prints the CPU time, the statuses and the iterations; --compare prints the CPU ratio and
how many rows are the same state with the same cost (1e-6 relative), and the first that is not.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run(args: argparse.Namespace) -> None:
    from workers.job import JobSpec, ShardSpec
    from workers.shard import cached_ocp, run_shard

    job = JobSpec(
        args.system,
        args.samples,
        shard_size=args.samples,
        seed=args.seed,
        check_fraction=0.0,
        sampling="task",
        rollout_steps=args.rollout_steps,
        solver_options=dict(args.option),
    )
    ocp = cached_ocp(args.system, job.solver_options)
    for solver in (
        "solver",
        "warm_solver",
        "fatrop_solver",
        "fatrop_warm_solver",
        "continued_solver",
        "fatrop_continued_solver",
    ):
        getattr(ocp, solver)  # built (or compiled) before the clock starts
    t0 = time.process_time()
    table, summary = run_shard(ShardSpec("bench", job, 0))
    cpu = time.process_time() - t0
    rows = table.to_pydict()
    x0 = table.column("x0").combine_chunks().to_numpy_ndarray()
    out = {"cpu_s": cpu, "counts": summary.status_counts, "cost": rows["cost"], "x0": x0.tolist()}
    out["iterations"] = rows["iterations"]
    args.json.write_text(json.dumps(out))
    ok = summary.status_counts.get("ok", 0)
    iterations = sum(rows["iterations"])
    print(f"{cpu:.1f} s CPU, {summary.status_counts}, {iterations} iterations, {ok / cpu * 3600:,.0f} ok/CPU-h")


def compare(before_path: Path, after_path: Path) -> None:
    before, after = json.loads(before_path.read_text()), json.loads(after_path.read_text())
    same_state = np.all(np.abs(np.array(before["x0"]) - np.array(after["x0"])) < 1e-9, axis=1)
    cb, ca = np.array(before["cost"], float), np.array(after["cost"], float)
    same = same_state & (np.abs(ca - cb) <= 1e-6 * np.maximum(1.0, np.abs(cb)))
    first = int(np.argmin(same)) if not same.all() else None
    print(
        f"CPU {before['cpu_s']:.1f} → {after['cpu_s']:.1f} s ({before['cpu_s'] / after['cpu_s']:.2f}×); "
        f"rows identical {int(same.sum())} of {len(same)}"
        + ("" if first is None else f"; the first that differs: {first} (cost {cb[first]:.6g} → {ca[first]:.6g})")
    )


def _option(text: str) -> tuple[str, object]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="wheelbot")
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--rollout-steps", type=int, default=120)
    ap.add_argument("--json", type=Path, help="where a run writes its rows")
    ap.add_argument(
        "--option",
        type=_option,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="an OCP setting the job overrides (JSON value), e.g. continued_max_iter=20; repeatable",
    )
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    args = ap.parse_args()
    if args.compare:
        compare(*args.compare)
    elif args.json is None:
        ap.error("--json (a run) or --compare BEFORE AFTER")
    else:
        run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
