"""The nominal plant as a campaign measures it: the expert (the MPC told θ_nom, in the system's
policy structure at its policy rate, and as it is, every OCP interval) and each model told θ_nom,
through the whole task on the nominal plant with the robot's noise of the campaign's nominal
episodes (seeds [--seed, 4, j, 0], j < --episodes), one process per episode for the expert.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/expert-reference.py --system wheelbot --seed 3 \
        --episodes 2 [--model DIR ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from workers.campaign import TEST, evaluate, expert_outcomes, nominal_noise_seeds
from workers.errors import PaampcError
from workers.model_card import load_model_card
from workers.systems import get_system


def _expert(system: str, seed: list[int], structured: bool) -> tuple[float, float]:
    t0 = time.perf_counter()
    ((reward, _),) = expert_outcomes(system, [None], [seed], structured=structured)
    return reward, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", required=True)
    ap.add_argument("--seed", type=int, default=0, help="campaign seed whose nominal episodes' noise is used")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--model", type=Path, action="append", default=[], help="a model directory (repeatable)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args()
    try:
        get_system(args.system)
        cards = {str(m): load_model_card(m, args.system) for m in args.model}
    except PaampcError as exc:
        ap.error(str(exc))
    if args.episodes < 1 or args.workers < 1:
        ap.error("--episodes and --workers: at least 1")
    seeds = nominal_noise_seeds(args.seed, TEST, args.episodes)
    out: dict[str, dict] = {}
    with ProcessPoolExecutor(args.workers) as pool:
        for name, structured in (("expert in the structure", True), ("MPC as it is", False)):
            runs = list(pool.map(_expert, [args.system] * len(seeds), seeds, [structured] * len(seeds)))
            out[name] = {"rewards": [r for r, _ in runs], "seconds": [t for _, t in runs]}
    for model, card in cards.items():
        rewards = [evaluate(card, np.zeros((0, 0)), [], [seed]).nominal_plant_reward for seed in seeds]
        out[model] = {"rewards": rewards}
    for name, figures in out.items():
        rewards = figures["rewards"]
        spent = f"; {sum(figures['seconds']):.0f} s" if "seconds" in figures else ""
        each = ", ".join(f"{r:.4f}" for r in rewards)
        print(f"{name}: mean {np.mean(rewards):.4f} over {len(rewards)} ({each}){spent}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
