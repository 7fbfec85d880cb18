"""A campaign from nothing, unattended: a service of its own (or one at --url) runs it to its end;
printed per round: samples (by kind), core-hours, and the test figures; at the end the wall time.

    .venv/bin/python bench/campaign.py --system cartpole [--seed 0] [--max-rounds 6] [--core-hours 5]
    .venv/bin/python bench/campaign.py --system pointmass --plugins tests/plugins

The recipe and targets are the system's own (workers.systems); --first-samples, --round-samples
and every other field of CampaignRecipe and CampaignTargets override them, as in `paampc campaign
start`. The service keeps its data in a fresh temporary directory unless --data-dir names one (a
campaign there resumes).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-rounds", type=int, default=6)
    ap.add_argument("--core-hours", type=float, default=5.0)
    ap.add_argument("--workers", type=int, default=2, help="CPUs of the service's local Ray")
    ap.add_argument("--data-dir", type=Path, default=None)
    ap.add_argument("--plugins", type=Path, default=None, help="a directory of system plugins to put on the path")
    ap.add_argument("--timeout-min", type=float, default=300.0)
    # the recipe's and the targets' flags, as `paampc campaign start` has them
    sys.path.insert(0, str(ROOT))
    from api.options import add_settings_options, settings_from_args
    from workers.systems import CampaignRecipe, CampaignTargets

    add_settings_options(ap, CampaignRecipe)
    add_settings_options(ap, CampaignTargets)
    args = ap.parse_args()
    if args.plugins is not None:
        import os

        sys.path.insert(0, str(args.plugins.resolve()))
        os.environ["PYTHONPATH"] = os.pathsep.join([str(args.plugins.resolve()), str(ROOT)])

    from fastapi.testclient import TestClient

    from api.app import create_app
    from services.service import ServiceSettings, SynthesisService
    from workers.systems import get_system

    system = get_system(args.system)
    recipe = settings_from_args(CampaignRecipe, args, system.campaign_recipe).model_dump()
    targets = settings_from_args(CampaignTargets, args, system.campaign_targets).model_dump()
    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="paampc-campaign-"))
    settings = ServiceSettings(
        data_dir=data_dir, num_cpus=args.workers, max_in_flight=args.workers, max_trainings=args.workers
    )
    service = SynthesisService(settings)
    body = {
        "system": args.system,
        "seed": args.seed,
        "budget": {"max_rounds": args.max_rounds, "core_hours": args.core_hours},
        "recipe": recipe,
        "targets": targets,
    }
    t0 = time.perf_counter()
    with TestClient(create_app(service=service)) as client:
        # a campaign of this system and seed left unfinished in --data-dir resumes, even where this
        # code's spec differs from the one that started it (a field added since has its default)
        items = client.get("/api/v1/campaigns", params={"limit": 100}).json()["items"]
        unfinished = [c for c in items if c["state"] in ("queued", "running") and c["system"] == args.system]
        unfinished = [c for c in unfinished if c["spec"]["seed"] == args.seed]
        if unfinished:
            row = unfinished[0]
            print(f"resuming campaign {row['id']} at round {row['round']}, {row['step']}", file=sys.stderr, flush=True)
        else:
            res = client.post("/api/v1/campaigns", json=body, headers={"Idempotency-Key": f"bench-{args.seed}"})
            if res.status_code >= 400:
                print(f"the service refused the campaign: {res.status_code} {res.text}", file=sys.stderr)
                return 2
            row = res.json()
        campaign_id, printed = row["id"], 0
        print(f"campaign {campaign_id} in {data_dir}", file=sys.stderr, flush=True)
        while time.perf_counter() - t0 < 60 * args.timeout_min:
            row = client.get(f"/api/v1/campaigns/{campaign_id}").json()
            done = [r for r in row["rounds"] if "test" in r]
            for r in done[printed:]:
                print(
                    json.dumps(
                        {
                            "round": r["round"],
                            "kind": r["kind"],
                            "samples": r["samples_by_kind"],
                            "probe": {k: v for k, v in r.get("probe", {}).items() if k != "failed_plants"},
                            "samples_total": r["samples_total"],
                            "core_hours": r["core_hours"],
                            "wall_s": time.perf_counter() - t0,
                            "round_wall_s": r["wall_s"],
                            "test": r["test"],
                        }
                    ),
                    flush=True,
                )
            printed = len(done)
            if row["state"] not in ("queued", "running"):
                break
            time.sleep(2.0)
    service.close()
    print(
        json.dumps(
            {
                "state": row["state"],
                "stop_reason": row["stop_reason"],
                "error": row["error"],
                "best_model_id": row["best_model_id"],
                "core_hours": row["core_hours"],
                "wall_s": time.perf_counter() - t0,
                "rounds": len(row["rounds"]),
            }
        ),
        flush=True,
    )
    return 0 if row["state"] in ("succeeded", "stopped") else 1


if __name__ == "__main__":
    sys.exit(main())
