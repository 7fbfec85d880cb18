"""The paper's simulation study: TuRBO against Sobol (and Optuna's samplers, ``--strategies``) on
random plant instances, all with the same networks and no retraining, under a robot's randomness.

For each instance (true parameters uniform in the paper's bounds), each seed and each strategy,
a study of E episodes: the first episode runs θ_nom, then the strategy suggests θ in the paper's
bounds (TuRBO with the system's study defaults and the tuned TurboSettings defaults, Sobol the
baseline). Episodes carry the system's noise (:attr:`System.episode_noise`), seeded by
(instance, seed, episode) and so the same for both strategies at the same episode: the two are
paired per instance and seed (common random numbers). Studies run on ``--workers`` processes.

Prints the mean best-so-far reward after 5, 10 and 20 episodes per strategy, a paired bootstrap
95 % interval of TuRBO − Sobol at each (resampling instances; each instance's difference is the
mean over its seeds) and the share of studies whose best beats the θ_nom episode; writes a CSV of
every episode, a JSON of the summary and the figure: mean, min and max of the best-so-far reward
per episode for each strategy, with the θ_nom reward as a reference line.

    .venv/bin/python bench/simulation_study.py [--instances 100] [--seeds 3] [--episodes 20]
    .venv/bin/python bench/simulation_study.py --instances 12 --turbo '{"n_init": 4}' --strategies turbo
    .venv/bin/python bench/simulation_study.py --robots 4   # rounds of 4 robots (bench/batch_tuning.py compares)
    .venv/bin/python bench/simulation_study.py --first-instance 1000 --strategies turbo,sobol,optuna-tpe,optuna-gp
    .venv/bin/python bench/simulation_study.py --model models/wheelbot --strategies turbo,turbo-budget --max-crashes 1
    .venv/bin/python bench/simulation_study.py --model models/wheelbot --from-csv A/rewards.csv --from-csv B/rewards.csv

``--from-csv`` runs no study: it prints the summary of earlier runs' episodes, pooled (runs on
disjoint instances make one larger set). Per strategy the crash figures count the tuning episodes
(after θ_nom's): their crashed share, the studies with a crash, and the crashed share of the
episodes after a study's first crash (what a budget of one crash acts on).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
import warnings
from multiprocessing import Pool
from pathlib import Path

import numpy as np

from workers.model_card import load_model_card
from workers.optuna_samplers import OPTUNA_STRATEGIES, optuna_suggest

ROOT = Path(__file__).resolve().parents[1]
WARM_STARTS = ("turbo-nominal", "turbo-sibling", "turbo-same")
"""TuRBO with a head start (StudyCreate.warm_start): from a NOMINAL_EPISODES-episode TuRBO study on
the nominal plant (a simulation, one per seed), from another instance's SIBLING_EPISODES-episode
TuRBO study (a sibling robot: instance i + SIBLING_OFFSET), or from the same instance's earlier
SIBLING_EPISODES-episode study under study seed + SAME_SEED_OFFSET (the same robot tuned before,
other noise: a source on the same plant)."""
CRASH_VARIANTS = ("turbo-budget", "turbo-constraint")
"""TuRBO with a crash budget (``max_crashes`` = ``--max-crashes``: the constraint GP once it is
spent) and with every crash a constraint from the start (``crashes = "constraint"``)."""
STRATEGIES = ("turbo", "sobol", *OPTUNA_STRATEGIES, *WARM_STARTS, *CRASH_VARIANTS)
"""paampc's, the peers a user might pick instead (Optuna's TPE and GP samplers), the head starts,
the crash handlings."""
NOMINAL_EPISODES, SIBLING_EPISODES, SIBLING_OFFSET, SAME_SEED_OFFSET = 100, 20, 500, 50
NOMINAL_STUDY = 999
"""The study-seed stand-in for the nominal plant's instance number."""
CHECKPOINTS = (5, 10, 20)
"""Episodes after which the best so far is compared."""


def _single_threaded() -> None:
    """Each worker process one core: the GP fits would otherwise fight over both."""
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)


def run_study(
    instance: int | None,
    seed: int,
    strategy: str,
    episodes: int,
    model_dir: str,
    turbo: dict,
    noisy: bool,
    robots: int = 1,
    source: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[list[float], list[bool], list[np.ndarray]]:
    """Rewards, crashes and unit-cube points of one study on one instance (None: the nominal
    plant; episode 0 is θ_nom), in rounds of ``robots`` episodes: every round one batch of that
    many θ (TuRBO: one GP fit; Sobol: consecutive points), all told, in the batch's order, before
    the next round (robots in lockstep); the first round starts with θ_nom. Episode k's noise is
    the same for any ``robots`` and strategy. ``source``: TuRBO's head start, (x, told y)."""
    from api.client import load_policy
    from workers.robot_sim import SimulatedRobot
    from workers.systems import get_system
    from workers.turbo import TurboSettings, initial_state, sobol_batch, turbo_suggest_batch, update_state

    policy = load_policy(model_dir)
    robot = SimulatedRobot(policy, instance_seed=None if instance is None else 10_000 + instance, noisy=noisy)
    nom = policy.theta_nominal
    bound = policy.card.theta_bound
    lo, hi = nom - bound, nom + bound
    defaults = get_system(policy.card.system).study
    settings = TurboSettings(
        **{
            "length_init": defaults.length_init,
            "failure_tolerance": defaults.failure_tolerance,
            "plateau_reward": defaults.failure_reward,
            **turbo,
        }
    )
    study_seed = (NOMINAL_STUDY if instance is None else instance) * 1000 + seed
    x_nom = (nom - lo) / (hi - lo)
    xs: list[np.ndarray] = []
    ys: list[float] = []
    crashed: list[bool] = []
    state = initial_state(nom.size, settings)
    while len(ys) < episodes:
        k, q = len(ys), min(robots, episodes - len(ys))
        batch = [x_nom] if k == 0 else []
        rest = q - len(batch)
        if rest and strategy == "sobol":
            batch += list(sobol_batch(k + len(batch) - 1, rest, nom.size, seed=study_seed))
        elif rest and strategy in OPTUNA_STRATEGIES:  # a crash told as the failure reward, as the service does
            told = [defaults.failure_reward if c else y for y, c in zip(ys, crashed, strict=True)]
            x, pending = np.array(xs).reshape(-1, nom.size), np.array(batch).reshape(-1, nom.size)
            batch += list(optuna_suggest(strategy, x, np.array(told), pending, study_seed * 100 + k, rest))
        elif rest:
            # before any reward θ_nom stands in as the observation (the service does the same)
            x, y, failed = (np.array(xs), np.array(ys), np.array(crashed)) if k else (x_nom[None], [0.0], [False])
            none = np.zeros((0, nom.size))
            seed_k = study_seed * 100 + k
            batch += list(
                turbo_suggest_batch(
                    x, np.array(y), none, state, settings, seed_k, rest, np.array(failed), study_seed, source
                )
            )
        for j, x in enumerate(batch):
            out = robot.run(lo + x * (hi - lo), seed=study_seed * 1000 + k + j)  # the same noise for all
            xs.append(x)
            ys.append(out.reward)
            crashed.append(out.crashed)
            state = update_state(state, settings, out.reward)
    return ys, crashed, xs


def told(study: tuple[list[float], list[bool], list[np.ndarray]], model_dir: str) -> tuple[np.ndarray, np.ndarray]:
    """A study's trials as a head start takes them: (x, rewards), a crash at the failure reward."""
    from workers.systems import get_system

    failure = get_system(load_model_card(model_dir).system).study.failure_reward
    ys, crashed, xs = study
    return np.array(xs), np.array([failure if c else y for y, c in zip(ys, crashed, strict=True)])


def variant_settings(strategy: str, turbo: dict, max_crashes: int) -> dict:
    """The TurboSettings overrides of ``strategy``: ``turbo``'s, and a crash variant's own."""
    if strategy == "turbo-budget":
        return {**turbo, "max_crashes": max_crashes}
    if strategy == "turbo-constraint":
        return {**turbo, "crashes": "constraint"}
    return turbo


def _run(args: tuple) -> tuple[tuple[int, int, str], list[float], list[bool]]:
    instance, seed, strategy, episodes, model, turbo, noisy, robots, source, max_crashes = args
    if strategy in ("turbo-sibling", "turbo-same"):
        other, other_seed = (
            (instance + SIBLING_OFFSET, seed) if strategy == "turbo-sibling" else (instance, seed + SAME_SEED_OFFSET)
        )
        source = told(run_study(other, other_seed, "turbo", SIBLING_EPISODES, model, turbo, noisy), model)
    plain = "turbo" if strategy in WARM_STARTS + CRASH_VARIANTS else strategy
    settings = variant_settings(strategy, turbo, max_crashes)
    ys, crashed, _ = run_study(instance, seed, plain, episodes, model, settings, noisy, robots, source)
    return (instance, seed, strategy), ys, crashed


def _nominal_source(args: tuple) -> tuple[int, tuple[np.ndarray, np.ndarray]]:
    seed, model, turbo, noisy = args
    return seed, told(run_study(None, seed, "turbo", NOMINAL_EPISODES, model, turbo, noisy), model)


def paired_bootstrap(diff: np.ndarray, rng: np.random.Generator, draws: int = 10_000) -> tuple[float, float]:
    """95 % percentile interval of the mean of ``diff`` (one value per instance), instances resampled."""
    idx = rng.integers(0, diff.size, size=(draws, diff.size))
    means = diff[idx].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def summarise(
    rewards: dict[tuple[int, int, str], list[float]],
    strategies: tuple[str, ...],
    crashes: dict[tuple[int, int, str], list[bool]] | None = None,
) -> dict:
    """The study's figures: mean best after each checkpoint, paired intervals, share improved,
    and (with ``crashes``) the share of tuning episodes (after θ_nom's) that crashed."""
    instances = sorted({i for i, _, _ in rewards})
    seeds = sorted({s for _, s, _ in rewards})
    # best[strategy]: (instances, seeds, episodes) best so far
    best = {
        st: np.maximum.accumulate(np.array([[rewards[(i, s, st)] for s in seeds] for i in instances]), axis=2)
        for st in strategies
    }
    first = strategies[0]
    initial = np.array([[rewards[(i, s, first)][0] for s in seeds] for i in instances])
    n_ep = best[first].shape[2]
    out: dict = {
        "instances": len(instances),
        "seeds": len(seeds),
        "episodes": n_ep,
        "initial_mean": float(initial.mean()),
        "initial_min": float(initial.min()),
    }
    for st, b in best.items():
        out[st] = {
            "mean_best": {k: float(b[:, :, k - 1].mean()) for k in CHECKPOINTS if k <= n_ep},
            "improved_share": float(np.mean(b[:, :, -1] > initial + 1e-3)),
            "min_final": float(b[:, :, -1].min()),
        }
        if crashes is not None:
            studies = [cs[1:] for (_, _, name), cs in crashes.items() if name == st]
            tuning = [c for cs in studies for c in cs]
            # what a budget of one crash changes: the episodes after a study's first tuning crash
            after = [c for cs in studies if any(cs) for c in cs[cs.index(True) + 1 :]]
            out[st]["tuning_crash_share"] = float(np.mean(tuning)) if tuning else 0.0
            out[st]["crashed_studies"] = sum(any(cs) for cs in studies)
            out[st]["crash_share_after_first"] = float(np.mean(after)) if after else 0.0
    rng = np.random.default_rng(0)
    # TuRBO and each head start against every other strategy, paired per instance
    references = [a for a in ("turbo", *WARM_STARTS, *CRASH_VARIANTS) if a in strategies]
    for a, b in ((a, b) for a in references for b in strategies if b != a):
        if b in references and references.index(b) > references.index(a):
            continue  # one sign of each pair: a head start (a crash variant) minus cold TuRBO
        out[f"{a}_minus_{b}"] = {}
        for k in CHECKPOINTS:
            if k > n_ep:
                continue
            diff = (best[a][:, :, k - 1] - best[b][:, :, k - 1]).mean(axis=1)
            lo, hi = paired_bootstrap(diff, rng)
            out[f"{a}_minus_{b}"][k] = {
                "mean": float(diff.mean()),
                "ci95": [lo, hi],
                "instances_ahead": int(np.sum(diff > 1e-9)),
                "instances_behind": int(np.sum(diff < -1e-9)),
            }
    out["_best"] = best
    return out


def plot(summary: dict, system: str, path: Path, noisy: bool) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from workers.systems import get_system

    fig, ax = plt.subplots(figsize=(6, 3.6))
    colours = {
        "turbo": "tab:blue",
        "sobol": "tab:brown",
        "optuna-tpe": "tab:green",
        "optuna-gp": "tab:purple",
        "turbo-nominal": "tab:cyan",
        "turbo-sibling": "tab:olive",
        "turbo-same": "tab:gray",
        "turbo-budget": "tab:red",
        "turbo-constraint": "tab:pink",
    }
    for st, b in summary["_best"].items():
        flat = b.reshape(-1, b.shape[2])
        episodes = np.arange(1, flat.shape[1] + 1)
        ax.plot(episodes, flat.mean(0), color=colours[st], lw=2, label=f"{st} (mean best so far)")
        ax.fill_between(episodes, flat.min(0), flat.max(0), color=colours[st], alpha=0.15)
    ax.axhline(summary["initial_mean"], color="gray", ls="--", label="θ_nom episode (mean)")
    ax.set_xlabel("episode")
    ax.set_ylabel("best reward so far")
    # the min band reaches the failure reward: show it, not far below it
    ax.set_ylim(bottom=max(ax.get_ylim()[0], get_system(system).study.failure_reward - 0.05))
    ax.set_title(
        f"{system}: {summary['instances']} instances × {summary['seeds']} seeds, "
        f"{'noisy' if noisy else 'noise-free'} episodes",
        fontsize=9,
    )
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def run_studies(args: argparse.Namespace, strategies: tuple[str, ...], turbo: dict, noisy: bool) -> tuple[dict, dict]:
    """Every study of the run on ``args.workers`` processes: (rewards, crashes) per (instance, seed, strategy)."""
    model, t0 = str(args.model), time.perf_counter()
    rewards: dict[tuple[int, int, str], list[float]] = {}
    crashes: dict[tuple[int, int, str], list[bool]] = {}
    with Pool(args.workers, initializer=_single_threaded) as pool:
        nominal: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        if "turbo-nominal" in strategies:  # the simulated sources first, one per seed
            nominal = dict(pool.map(_nominal_source, [(s, model, turbo, noisy) for s in range(args.seeds)]))
        tasks = [
            (
                i,
                s,
                st,
                args.episodes,
                model,
                turbo,
                noisy,
                args.robots,
                nominal.get(s) if st == "turbo-nominal" else None,
                args.max_crashes,
            )
            for st in strategies  # TuRBO's studies first: they are the long ones
            for i in range(args.first_instance, args.first_instance + args.instances)
            for s in range(args.seeds)
        ]
        for done, (key, ys, crashed) in enumerate(pool.imap_unordered(_run, tasks), start=1):
            rewards[key], crashes[key] = ys, crashed
            # progress on stderr: a wheelbot study of 100 instances takes an hour
            print(f"{done}/{len(tasks)} studies done, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return rewards, crashes


CSV_HEADER = ["instance", "seed", "strategy", "episode", "reward", "crashed"]


def read_csv(paths: list[Path], strategies: tuple[str, ...]) -> tuple[dict, dict]:
    """(rewards, crashes) of ``strategies`` from earlier runs' rewards.csv, pooled (runs on
    disjoint instances, or the same studies, which must then agree)."""
    rewards: dict[tuple[int, int, str], dict[int, float]] = {}
    crashes: dict[tuple[int, int, str], dict[int, bool]] = {}
    for path in paths:
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                if row["strategy"] not in strategies:
                    continue
                key = (int(row["instance"]), int(row["seed"]), row["strategy"])
                k, y = int(row["episode"]), float(row["reward"])
                if rewards.setdefault(key, {}).setdefault(k, y) != y:
                    raise SystemExit(f"{path}: study {key} episode {k} differs from an earlier file's")
                crashes.setdefault(key, {})[k] = row["crashed"] == "1"
    missing = set(strategies) - {st for _, _, st in rewards}
    if missing:
        raise SystemExit(f"--from-csv: no episodes of {', '.join(sorted(missing))}")
    return (
        {key: [ys[k] for k in sorted(ys)] for key, ys in rewards.items()},
        {key: [cs[k] for k in sorted(cs)] for key, cs in crashes.items()},
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=100)
    ap.add_argument(
        "--first-instance",
        type=int,
        default=0,
        help="instances first … first+n−1: from 1000 on, plants that no default of TuRBO was chosen on (0–99)",
    )
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "cartpole")
    ap.add_argument("--strategies", default="turbo,sobol", help=f"comma-separated, of {', '.join(STRATEGIES)}")
    ap.add_argument("--turbo", default="{}", help="TurboSettings overrides as JSON (variants)")
    ap.add_argument(
        "--max-crashes", type=int, default=1, help="turbo-budget's crash budget (TurboSettings.max_crashes)"
    )
    ap.add_argument("--deterministic", action="store_true", help="noise-free episodes")
    ap.add_argument(
        "--robots", type=int, default=1, help="robots in lockstep: rounds of this many episodes, one ask of as many"
    )
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", type=Path, default=ROOT / "paampc-data" / "simulation-study")
    ap.add_argument("--figure", type=Path, default=None, help="default: docs/simulation_study_<system>.png")
    ap.add_argument(
        "--from-csv",
        type=Path,
        action="append",
        default=[],
        help="no studies: the summary of earlier runs' rewards.csv (repeatable: pooled), --strategies of them",
    )
    args = ap.parse_args()
    strategies = tuple(s for s in args.strategies.split(",") if s)
    if not strategies or not set(strategies) <= set(STRATEGIES):
        ap.error(f"--strategies takes {', '.join(STRATEGIES)}")
    if not 1 <= args.robots <= 64:
        ap.error("--robots takes 1 to 64 (what one ask may be for)")
    turbo = json.loads(args.turbo)
    args.out.mkdir(parents=True, exist_ok=True)
    system = load_model_card(args.model).system
    noisy = not args.deterministic
    t0 = time.perf_counter()
    if args.from_csv:
        rewards, crashes = read_csv(args.from_csv, strategies)
    else:
        rewards, crashes = run_studies(args, strategies, turbo, noisy)
    wall = time.perf_counter() - t0
    with open(args.out / "rewards.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_HEADER)
        for key in sorted(rewards):
            for k, (y, c) in enumerate(zip(rewards[key], crashes[key], strict=True)):
                w.writerow([*key, k, y, int(c)])
    summary = summarise(rewards, strategies, crashes)
    summary.update(
        system=system,
        noisy=noisy,
        turbo_settings=turbo,
        max_crashes=args.max_crashes,
        robots=args.robots,
        wall_s=wall,
        workers=args.workers,
        crash_share=float(np.mean([c for cs in crashes.values() for c in cs])),
    )
    print(
        f"== simulation study ({system}, {'noisy' if noisy else 'noise-free'} episodes, TuRBO overrides {turbo}): "
        f"{summary['instances']} instances x {summary['seeds']} seeds x {summary['episodes']} episodes "
        f"({args.robots} per round), "
        + (
            f"read from {len(args.from_csv)} runs' rewards.csv =="
            if args.from_csv
            else f"{wall:.0f} s on {args.workers} processes =="
        )
    )
    print(
        f"θ_nom episode: mean {summary['initial_mean']:.3f}, min {summary['initial_min']:.3f}; "
        f"crashed episodes {summary['crash_share']:.1%}"
    )
    for st in strategies:
        r = summary[st]
        means = " / ".join(f"{v:.4f}" for v in r["mean_best"].values())
        print(
            f"{st:<13} mean best after {'/'.join(map(str, r['mean_best']))} episodes: {means}; "
            f"improved on θ_nom in {r['improved_share']:.1%} of studies; worst final {r['min_final']:.3f}; "
            f"tuning episodes crashed {r['tuning_crash_share']:.1%} ({r['crashed_studies']} studies with a crash; "
            f"after a study's first crash {r['crash_share_after_first']:.1%})"
        )
    for name, k, d in ((n, k, d) for n, v in summary.items() if "_minus_" in n for k, d in v.items()):
        print(
            f"{name.replace('_minus_', ' − ')} after {k:>2}: {d['mean']:+.4f}, paired bootstrap 95 % "
            f"[{d['ci95'][0]:+.4f}, {d['ci95'][1]:+.4f}]; "
            f"instances ahead {d['instances_ahead']}, behind {d['instances_behind']}"
        )
    best = summary.pop("_best")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    figure = args.figure or ROOT / "docs" / f"simulation_study_{system}.png"
    summary["_best"] = best
    plot(summary, system, figure, noisy)
    print(f"wrote {args.out / 'rewards.csv'}, {args.out / 'summary.json'} and {figure}")


if __name__ == "__main__":
    main()
