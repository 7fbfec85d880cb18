"""Several robots on one study: does a batch of Q robots per round (one ask of Q, one GP fit, batch
Thompson sampling) reach a reward in fewer wall-clock rounds than one robot?

For each random plant instance and seed, TuRBO studies with 1 and with each Q of ``--robots``
robots in lockstep, ``--rounds`` rounds each (a round: Q episodes on Q identical robots of the
instance, then the next ask), paired per instance: episode k carries the same noise whatever Q
(``bench/simulation_study.py``'s run_study). Prints the mean best-so-far reward after k rounds
and after k episodes for each Q, the paired difference to the smallest Q with a bootstrap 95 % interval
over instances (at equal rounds: wall-clock time; at equal episodes: robot time), and the rounds
each needs to reach ``--target`` (a study that never does counts as rounds + 1); writes the
summary as JSON and every episode's reward as CSV beside it.

    nice -n 10 .venv/bin/python bench/batch_tuning.py --instances 20 --rounds 20 --robots 1,4
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import os
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("simulation_study", ROOT / "bench" / "simulation_study.py")
study = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(study)  # type: ignore[union-attr]


def _run(args: tuple) -> tuple[tuple[int, int, int], list[float]]:
    instance, seed, robots, rounds, model, turbo, noisy = args
    ys, *_ = study.run_study(instance, seed, "turbo", robots * rounds, model, turbo, noisy, robots)
    return (instance, seed, robots), ys


def best_after(rewards: list[float], robots: int) -> tuple[np.ndarray, np.ndarray]:
    """Best reward so far after each episode (E,) and after each round (E / robots,)."""
    best = np.maximum.accumulate(np.asarray(rewards))
    return best, best[robots - 1 :: robots]


def summarise(rewards: dict[tuple[int, int, int], list[float]], target: float) -> dict:
    """Per Q: mean best after each round and episode, paired differences to Q = 1, rounds to target."""
    instances = sorted({i for i, _, _ in rewards})
    seeds = sorted({s for _, s, _ in rewards})
    qs = sorted({q for _, _, q in rewards})
    rng = np.random.default_rng(0)
    per_round, per_episode = {}, {}
    for q in qs:  # (instances, seeds, rounds) and (instances, seeds, episodes)
        curves = [[best_after(rewards[(i, s, q)], q) for s in seeds] for i in instances]
        per_episode[q] = np.array([[c[0] for c in row] for row in curves])
        per_round[q] = np.array([[c[1] for c in row] for row in curves])
    rounds = per_round[qs[0]].shape[2]
    out: dict = {"instances": len(instances), "seeds": len(seeds), "rounds": rounds, "target": target}
    for q in qs:
        reached = per_round[q] >= target
        to_target = np.where(reached.any(axis=2), reached.argmax(axis=2) + 1, rounds + 1)
        out[q] = {
            "mean_best_after_rounds": per_round[q].mean(axis=(0, 1)).tolist(),
            "mean_best_after_episodes": per_episode[q].mean(axis=(0, 1)).tolist(),
            "reached_share": float(reached.any(axis=2).mean()),
            "mean_rounds_to_target": float(to_target.mean()),
        }
        if q == qs[0]:
            continue
        diffs = {}
        for label, a, b in (
            ("equal_rounds", per_round[q], per_round[qs[0]]),
            ("equal_episodes", per_episode[q], per_episode[qs[0]][:, :, : per_episode[q].shape[2]]),
        ):
            n = min(a.shape[2], b.shape[2])
            d = (a[:, :, :n] - b[:, :, :n]).mean(axis=1)  # (instances, n): mean over seeds
            diffs[label] = [
                {"mean": float(d[:, k].mean()), "ci95": list(study.paired_bootstrap(d[:, k], rng))} for k in range(n)
            ]
        out[q]["minus_reference"] = diffs
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=20, help="asks per study: each Q runs Q x rounds episodes")
    ap.add_argument("--robots", default="1,4", help="comma-separated batch sizes; the smallest is the reference")
    ap.add_argument("--target", type=float, default=0.85, help="reward whose rounds to reach are counted")
    ap.add_argument("--checkpoints", default="1,2,3,5,10,20", help="rounds (and episodes) to print")
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "cartpole")
    ap.add_argument("--turbo", default="{}", help="TurboSettings overrides as JSON")
    ap.add_argument("--deterministic", action="store_true", help="noise-free episodes")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", type=Path, default=ROOT / "paampc-data" / "batch-tuning" / "summary.json")
    args = ap.parse_args()
    qs = sorted({int(q) for q in args.robots.split(",") if q})
    if not qs or not all(1 <= q <= 64 for q in qs):
        ap.error("--robots takes batch sizes from 1 to 64")
    checkpoints = [int(k) for k in args.checkpoints.split(",") if k]
    turbo, noisy = json.loads(args.turbo), not args.deterministic
    tasks = [
        (i, s, q, args.rounds, str(args.model), turbo, noisy)
        for q in sorted(qs, reverse=True)  # the long studies first
        for i in range(args.instances)
        for s in range(args.seeds)
    ]
    t0 = time.perf_counter()
    rewards: dict[tuple[int, int, int], list[float]] = {}
    with Pool(args.workers, initializer=study._single_threaded) as pool:
        for key, ys in pool.imap_unordered(_run, tasks):
            rewards[key] = ys
    wall = time.perf_counter() - t0
    summary = summarise(rewards, args.target)
    summary.update(wall_s=wall, workers=args.workers, noisy=noisy, turbo_settings=turbo)
    print(
        f"== batch tuning: {summary['instances']} instances x {summary['seeds']} seeds x {args.rounds} rounds, "
        f"TuRBO with {', '.join(map(str, qs))} robots per round, {'noisy' if noisy else 'noise-free'} episodes, "
        f"{wall:.0f} s on {args.workers} processes =="
    )
    ref = qs[0]
    for q in qs:
        r = summary[q]
        ks = [k for k in checkpoints if k <= len(r["mean_best_after_rounds"])]
        after_rounds = "  ".join(f"{k}: {r['mean_best_after_rounds'][k - 1]:.4f}" for k in ks)
        ks_ep = [k for k in checkpoints if k <= len(r["mean_best_after_episodes"])]
        after_episodes = "  ".join(f"{k}: {r['mean_best_after_episodes'][k - 1]:.4f}" for k in ks_ep)
        print(f"Q={q:<2} mean best after rounds   {after_rounds}")
        print(f"     mean best after episodes {after_episodes}")
        print(
            f"     reached {args.target:g} in {r['reached_share']:.0%} of studies; "
            f"mean rounds to it {r['mean_rounds_to_target']:.2f} (never: {args.rounds + 1})"
        )
        for label, diffs in r.get("minus_reference", {}).items():
            ks_d = [k for k in checkpoints if k <= len(diffs)]
            cells = "  ".join(
                f"{k}: {diffs[k - 1]['mean']:+.4f} [{diffs[k - 1]['ci95'][0]:+.4f}, {diffs[k - 1]['ci95'][1]:+.4f}]"
                for k in ks_d
            )
            print(f"     Q={q} - Q={ref} at {label.replace('_', ' ')}: {cells}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({str(k): v for k, v in summary.items()}, indent=2))
    episodes_csv = args.out.with_name("rewards.csv")
    with open(episodes_csv, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["instance", "seed", "robots", "episode", "round", "reward"])
        for (i, s, q), ys in sorted(rewards.items()):
            w.writerows([i, s, q, k, k // q, y] for k, y in enumerate(ys))
    print(f"wrote {args.out} and {episodes_csv}")


if __name__ == "__main__":
    main()
