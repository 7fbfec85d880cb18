"""Models of one system side by side on the same plants: a campaign's test evaluation
(workers.campaign.evaluate_set: the whole task with the robot's noise, told θ_nom and told the true
θ, and the nominal plant) on the test set of campaign seed ``--seed``, the plants split across
``--workers`` processes.
With a seed no campaign ran, the plants took no part in any choice. Each model's crashed plants
are listed; ``--expert`` runs the expert (the MPC told θ_nom, in the system's policy structure at
its policy rate: what a perfect imitation would do) on those plants too, to tell a
crash the imitation causes from a plant no controller told θ_nom holds (on the same noise).

    OMP_NUM_THREADS=1 .venv/bin/python scripts/compare-models.py --seed 1 --instances 100 \
        models/wheelbot DIR [DIR ...] [--expert] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from workers.campaign import TEST, Evaluation, evaluate_set, expert_outcomes, instance_thetas, joined, noise_seeds
from workers.model_card import CARD_FILE, load_model_card
from workers.systems import get_system


def _part(model_dir: str, seed: int, n: int, part: int, parts: int, nominal_episodes: int) -> Evaluation:
    return evaluate_set(load_model_card(model_dir), seed, TEST, n, None, part, parts, nominal_episodes)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", type=Path, help="model directories (each with a model.json)")
    ap.add_argument("--seed", type=int, default=1, help="campaign seed whose test set is used")
    ap.add_argument("--instances", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--nominal-episodes", type=int, default=2, help="noisy episodes on the nominal plant")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--expert", action="store_true", help="run the expert on every plant a model crashed on")
    args = ap.parse_args()
    for model in args.models:
        if not (model / CARD_FILE).is_file():
            ap.error(f"{model} has no {CARD_FILE}")
    if args.instances < 1 or args.workers < 1 or args.nominal_episodes < 1:
        ap.error("--instances, --workers and --nominal-episodes: at least 1")
    systems = {load_model_card(m).system for m in args.models}
    if len(systems) != 1:
        ap.error(f"the models are of several systems: {sorted(systems)}")
    system = systems.pop()
    thetas = instance_thetas(get_system(system), args.seed, TEST, args.instances)
    noise = noise_seeds(args.seed, TEST, args.instances)
    parts = min(args.workers, args.instances)
    out = {}
    with ProcessPoolExecutor(args.workers) as pool:
        for model in args.models:
            t0 = time.perf_counter()
            futures = [
                pool.submit(_part, str(model), args.seed, args.instances, i, parts, args.nominal_episodes)
                for i in range(parts)
            ]
            evaluation = joined([f.result() for f in futures])
            figures = evaluation.figures(args.seed)
            crashes = {i: t for i, t in enumerate(evaluation.crash_s_nominal) if t is not None}
            out[str(model)] = {**figures, "crashes": crashes}
            print(
                f"{model}: {figures['crash_free']:.0%} crash-free told θ_nom; mean R_b "
                f"{figures['mean_reward_nominal']:.3f} / {figures['mean_reward_true']:.3f} (θ_nom / true θ); "
                f"success told the true θ {figures['success_true']:.0%}; gain {figures['gain']:+.3f} "
                f"[{figures['gain_low']:+.3f}, {figures['gain_high']:+.3f}]; nominal plant "
                f"{figures['nominal_plant_reward']:.3f}; {time.perf_counter() - t0:.0f} s; crashed told θ_nom "
                f"(plant: task time [s]): {', '.join(f'{i}: {t:.2f}' for i, t in crashes.items()) or 'none'}",
                flush=True,
            )
        if args.expert:
            crashed = sorted({i for figures in out.values() for i in figures["crashes"]})
            t0 = time.perf_counter()
            runs = pool.map(
                expert_outcomes,
                [system] * len(crashed),
                [[thetas[i]] for i in crashed],
                [[noise[i]] for i in crashed],
                [True] * len(crashed),
            )
            expert = {i: run[0] for i, run in zip(crashed, runs, strict=True)}
            out["expert"] = {
                "plants": crashed,
                "crashes": {i: t for i, (_, t) in expert.items() if t is not None},
                "rewards": {i: r for i, (r, _) in expert.items()},
            }
            said = [
                f"{i}: " + ("up" if t is None else f"crashed at {t:.2f}") + f" (R {r:.3f})"
                for i, (r, t) in expert.items()
            ]
            spent = time.perf_counter() - t0
            print(f"expert in the structure told θ_nom on the {len(crashed)} plants: {', '.join(said)}; {spent:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
