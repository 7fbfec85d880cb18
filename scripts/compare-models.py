"""Models of one system side by side on the same plants: a campaign's test evaluation
(workers.campaign.evaluate: the whole task, told θ_nom and told the true θ, and the nominal plant)
on the test set of campaign seed ``--seed``, the plants split across ``--workers`` processes.
With a seed no campaign ran, the plants took no part in any choice.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/compare-models.py --seed 1 --instances 100 \
        models/wheelbot DIR [DIR ...] [--json out.json]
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

from workers.campaign import TEST, Evaluation, evaluate, instance_thetas, joined
from workers.model_card import CARD_FILE, load_model_card
from workers.systems import get_system


def _part(model_dir: str, thetas: list[list[float]], nominal_plant: bool) -> Evaluation:
    return evaluate(load_model_card(model_dir), np.asarray(thetas), nominal_plant=nominal_plant)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", type=Path, help="model directories (each with a model.json)")
    ap.add_argument("--seed", type=int, default=1, help="campaign seed whose test set is used")
    ap.add_argument("--instances", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args()
    for model in args.models:
        if not (model / CARD_FILE).is_file():
            ap.error(f"{model} has no {CARD_FILE}")
    if args.instances < 1 or args.workers < 1:
        ap.error("--instances and --workers: at least 1")
    systems = {load_model_card(m).system for m in args.models}
    if len(systems) != 1:
        ap.error(f"the models are of several systems: {sorted(systems)}")
    thetas = instance_thetas(get_system(systems.pop()), args.seed, TEST, args.instances)
    parts = np.array_split(thetas, min(args.workers, args.instances))
    out = {}
    with ProcessPoolExecutor(args.workers) as pool:
        for model in args.models:
            t0 = time.perf_counter()
            futures = [pool.submit(_part, str(model), p.tolist(), i == 0) for i, p in enumerate(parts)]
            figures = joined([f.result() for f in futures]).figures(args.seed)
            out[str(model)] = figures
            print(
                f"{model}: {figures['crash_free']:.0%} crash-free told θ_nom; mean R_b "
                f"{figures['mean_reward_nominal']:.3f} / {figures['mean_reward_true']:.3f} (θ_nom / true θ); "
                f"success told the true θ {figures['success_true']:.0%}; gain {figures['gain']:+.3f} "
                f"[{figures['gain_low']:+.3f}, {figures['gain_high']:+.3f}]; nominal plant "
                f"{figures['nominal_plant_reward']:.3f}; {time.perf_counter() - t0:.0f} s",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
