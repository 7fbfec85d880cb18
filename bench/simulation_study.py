"""The paper's simulation study: TuRBO against Sobol on random plant instances, all with the
same networks and no retraining.

For each instance (true parameters uniform in the paper's bounds) and each strategy, a study of
E episodes: the first episode runs θ_nom, then each strategy suggests θ in the paper's bounds
(TuRBO with the system's study defaults: cartpole L_init = 0.4, wheelbot τ_fail = 3; Sobol the
baseline). Instances run as Ray tasks. Writes a CSV of every episode's reward and a PNG of the
mean, min and max of the best-so-far reward per episode for each strategy, with the initial
reward as a reference line.

    .venv/bin/python bench/simulation_study.py [--instances 100] [--episodes 20] [--out DIR]
    .venv/bin/python bench/simulation_study.py --model DIR-OF-A-WHEELBOT-MODEL --instances 6
"""

from __future__ import annotations

import argparse
import csv
import time
import warnings
from pathlib import Path

import numpy as np
import ray

from workers.model_card import load_model_card

ROOT = Path(__file__).resolve().parents[1]


def run_instance(instance: int, strategy: str, episodes: int, model_dir: str) -> list[float]:
    """Rewards of one study on one instance (episode 0 is θ_nom)."""
    warnings.filterwarnings("ignore")
    from api.client import load_policy
    from workers.robot_sim import SimulatedRobot
    from workers.systems import get_system
    from workers.turbo import TurboSettings, initial_state, sobol_suggest, turbo_suggest, update_state

    policy = load_policy(model_dir)
    robot = SimulatedRobot(policy, instance_seed=10_000 + instance)
    nom = policy.theta_nominal
    bound = policy.card.theta_bound
    lo, hi = nom - bound, nom + bound
    defaults = get_system(policy.card.system).study
    settings = TurboSettings(length_init=defaults.length_init, failure_tolerance=defaults.failure_tolerance)
    xs = [np.full(nom.size, 0.5)]
    ys = [robot.run(nom).reward]
    state = update_state(initial_state(nom.size, settings), settings, ys[0])
    for k in range(1, episodes):
        if strategy == "sobol":
            x = sobol_suggest(k - 1, nom.size, seed=instance)
        else:
            x = turbo_suggest(
                np.array(xs), np.array(ys), np.zeros((0, nom.size)), state, settings, seed=instance * 1000 + k
            )
        reward = robot.run(lo + x * (hi - lo)).reward
        xs.append(x)
        ys.append(reward)
        state = update_state(state, settings, reward)
    return ys


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "cartpole")
    ap.add_argument("--out", type=Path, default=ROOT / "paampc-data" / "simulation-study")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    system = load_model_card(args.model).system
    ray.init(num_cpus=None, include_dashboard=False, log_to_driver=False)
    task = ray.remote(num_cpus=1)(run_instance)
    t0 = time.perf_counter()
    refs = {
        (i, s): task.remote(i, s, args.episodes, str(args.model))
        for i in range(args.instances)
        for s in ("turbo", "sobol")
    }
    results = {key: ray.get(ref) for key, ref in refs.items()}
    wall = time.perf_counter() - t0
    with open(args.out / "rewards.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["instance", "strategy", "episode", "reward"])
        for (i, s), ys in sorted(results.items()):
            for k, y in enumerate(ys):
                w.writerow([i, s, k, y])
    best = {
        s: np.maximum.accumulate(np.array([results[(i, s)] for i in range(args.instances)]), axis=1)
        for s in ("turbo", "sobol")
    }
    initial = np.array([results[(i, "turbo")][0] for i in range(args.instances)])
    print(
        f"== simulation study ({system}): {args.instances} instances x {args.episodes} episodes, {wall:.0f} s "
        f"on {int(ray.cluster_resources().get('CPU', 1))} CPUs =="
    )
    print(f"initial (θ_nom) reward: mean {initial.mean():.3f}, min {initial.min():.3f}")
    for s, b in best.items():
        final = b[:, -1]
        improved = np.mean(final > initial + 1e-3)
        print(
            f"{s:<6} best after {args.episodes} episodes: mean {final.mean():.3f}, min {final.min():.3f}, "
            f"max {final.max():.3f}; improved on θ_nom in {improved:.0%} of instances; mean best after 5 / 10 "
            f"episodes {b[:, min(4, b.shape[1] - 1)].mean():.3f} / {b[:, min(9, b.shape[1] - 1)].mean():.3f}"
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    episodes = np.arange(1, args.episodes + 1)
    for s, colour in (("turbo", "tab:blue"), ("sobol", "tab:brown")):
        b = best[s]
        ax.plot(episodes, b.mean(0), color=colour, lw=2, label=f"{s} (mean best so far)")
        ax.fill_between(episodes, b.min(0), b.max(0), color=colour, alpha=0.2)
    ax.axhline(initial.mean(), color="gray", ls="--", label="initial θ_nom (mean)")
    ax.set_xlabel("episode")
    ax.set_ylabel("reward R")
    ax.set_title(f"{system}, {args.instances} random instances, same networks")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "simulation_study.png", dpi=120)
    print(f"wrote {args.out / 'rewards.csv'} and {args.out / 'simulation_study.png'}")


if __name__ == "__main__":
    main()
