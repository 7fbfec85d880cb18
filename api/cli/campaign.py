"""``paampc campaign``: start a campaign on a service and follow its rounds, or show one."""

from __future__ import annotations

import argparse
import time
import uuid
from datetime import UTC, datetime
from typing import Any

from api.options import add_settings_options, settings_from_args
from workers.systems import CampaignBudget, CampaignRecipe, CampaignTargets, get_system, system_names

FINISHED = ("succeeded", "stopped", "failed", "cancelled")


def add_campaign_parser(sub: argparse._SubParsersAction) -> None:
    campaign = sub.add_parser("campaign", help="make a policy worth tuning, unattended, on a running service")
    commands = campaign.add_subparsers(dest="campaign_command", required=True, parser_class=type(campaign))
    start = commands.add_parser("start", help="start a campaign (the system's targets and recipe unless given)")
    start.add_argument("--system", required=True, choices=system_names())
    start.add_argument("--seed", type=int, default=0, help="seed of its jobs and of its instances (default 0)")
    start.add_argument("--follow", action="store_true", help="then show each step until it ends")
    add_settings_options(start, CampaignBudget)
    # recipe and targets: a flag overrides that field of the system's own (workers.systems)
    add_settings_options(start, CampaignRecipe)
    add_settings_options(start, CampaignTargets)
    show = commands.add_parser("show", help="a campaign's rounds and figures")
    show.add_argument("campaign_id")
    show.add_argument("--follow", action="store_true", help="until it ends")
    for p in (start, show):
        p.add_argument("--url", default="http://127.0.0.1:8000", help="the service")
        p.add_argument("--token", default=None, help="an admin token (a service run with --auth)")


def cmd_campaign(args: argparse.Namespace) -> int:
    from api.client import CampaignClient

    with CampaignClient(args.url, args.token) as client:
        if args.campaign_command == "start":
            system = get_system(args.system)
            budget = settings_from_args(CampaignBudget, args)
            recipe = settings_from_args(CampaignRecipe, args, system.campaign_recipe)
            targets = settings_from_args(CampaignTargets, args, system.campaign_targets)
            body = {
                "system": args.system,
                "seed": args.seed,
                "budget": budget.model_dump(),
                "recipe": recipe.model_dump(),
                "targets": targets.model_dump(),
            }
            row = client.start(body, idempotency_key=f"cli-{uuid.uuid4().hex}")
            print(f"campaign {row['id']} ({row['system']}): {args.url}/api/v1/campaigns/{row['id']}", flush=True)
        else:
            row = client.get(args.campaign_id)
        shown = _show(row, None)
        while args.follow and row["state"] not in FINISHED:
            time.sleep(2.0)
            row = client.get(row["id"])
            shown = _show(row, shown)
    return 0 if row["state"] in ("queued", "running", "succeeded", "stopped") else 1


def _show(row: dict[str, Any], shown: tuple | None) -> tuple:
    """Print what changed since ``shown``: the step under way with an ETA, each finished round."""
    done = [r for r in row["rounds"] if "test" in r]
    now = (row["state"], row["round"], row["step"], len(done))
    if shown == now:
        return now
    for r in done[(shown[3] if shown else 0) :]:
        t = r["test"]
        print(
            f"round {r['round']}: {r.get('kind', '')}, {r.get('samples', 0)} samples ({r['samples_total']} in all), "
            f"{r['core_hours']:.3f} core-h; test on {t['instances']}: crash-free {t['crash_free']:.0%}, "
            f"success told θ {t['success_true']:.0%}, adaptation gain {t['gain']:+.4f} "
            f"[{t['gain_low']:+.4f}, {t['gain_high']:+.4f}], nominal plant {t['nominal_plant_reward']:.3f} "
            f"(the expert in the robot's structure {t['expert_nominal_reward']:.3f}), model {r['model_id']}",
            flush=True,
        )
    if row["state"] in FINISHED:
        reason = row["stop_reason"] or row["error"]
        print(
            f"{row['state']}: {reason}; best model {row['best_model_id']}, {row['core_hours']:.3f} core-h", flush=True
        )
    else:
        spent = f"{row['core_hours']:.3f} of {row['spec']['budget']['core_hours']:g} core-h spent"
        print(f"{row['state']}: round {row['round']}, {row['step']}; {spent}{_eta(row, len(done))}", flush=True)
    return now


def _eta(row: dict[str, Any], rounds_done: int) -> str:
    """At most the budget's remaining rounds at the mean wall time per round so far."""
    if not rounds_done:
        return ""
    created = datetime.fromisoformat(row["created_at"])
    per_round = (datetime.now(UTC) - created).total_seconds() / rounds_done
    left = row["spec"]["budget"]["max_rounds"] - rounds_done
    return f" (at most {left} more rounds, ~{per_round * left / 60:.0f} min at {per_round / 60:.1f} min a round)"
