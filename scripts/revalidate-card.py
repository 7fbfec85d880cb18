"""Run a model's stored closed-loop validation again, with its stored sizes (or ``--instances``
plants, where a model has none stored, e.g. a campaign's), on the plants it is drawn from now
(the campaigns' test set, which no choice sees: workers.training.validation), with the robot's
noise, and write it into the card; what chose the model (a seed, a weight) never saw these plants.
With ``--out DIR`` the validated card and every artifact rebuilt from it (weights.pt, model.onnx,
the C export: services.model_store.save_model) go to DIR instead, e.g. to ship a campaign's model.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/revalidate-card.py models/wheelbot [--instances 100]
    OMP_NUM_THREADS=1 .venv/bin/python scripts/revalidate-card.py CAMPAIGN_MODEL --instances 100 --out models/wheelbot
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.files import write_atomic
from services.model_store import save_model
from workers.model_card import CARD_FILE, load_model_card
from workers.training import ValidationSettings, validate_closed_loop
from workers.training.networks import torch_network


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_dir", type=Path, help="a directory with a model.json")
    ap.add_argument("--instances", type=int, default=None, help="plants (default: the stored validation's, else 20)")
    ap.add_argument("--out", type=Path, default=None, help="write the validated model, every artifact, here")
    args = ap.parse_args()
    model_dir = args.model_dir
    if not (model_dir / CARD_FILE).is_file():
        ap.error(f"{model_dir} has no {CARD_FILE}")  # exits 2
    if args.instances is not None and args.instances < 1:
        ap.error("--instances: must be at least 1")
    card = load_model_card(model_dir)
    stored = (card.validation or {}).get("settings") or {}
    instances = args.instances or stored.get("instances", 20)
    sizes = ValidationSettings(instances, stored.get("random_states", 10), seed=stored.get("seed", 0))
    t0 = time.perf_counter()
    validation = validate_closed_loop(card, sizes)
    if args.out is None:
        data = json.loads((model_dir / CARD_FILE).read_text())
        data["validation"] = validation
        write_atomic(model_dir / CARD_FILE, json.dumps(data).encode())
    else:
        # the card's networks are the trained weights (float64), so the state dicts rebuilt from
        # them are the training's own
        state = {"action": torch_network(card.action_net).state_dict()}
        state["sensitivity"] = torch_network(card.sensitivity_net).state_dict()
        save_model(replace(card, validation=validation), state, args.out)
    told_nom, told_true = validation["instances_theta_nominal"], validation["instances_theta_true"]
    low, high = validation["adaptation_gain_interval"]
    print(
        f"{args.out or model_dir}: {told_nom['episodes']} test plants; crashes told θ_nom "
        f"{told_nom['crash_rate']:.0%}, told the true θ {told_true['crash_rate']:.0%}; gain "
        f"{validation['adaptation_gain']:+.4f} [{low:+.4f}, {high:+.4f}]; {time.perf_counter() - t0:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
