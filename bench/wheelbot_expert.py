"""The wheelbot's yaw-step task (22 s, four 90° steps) run by the expert every network learns from
(the receding-horizon MPC), by the robot's deployed LQR alone, and by trained models, on the
nominal plant and on random plant instances; every figure is read against the expert's.

Controllers: the MPC (workers.mpc.MpcPolicy at IPOPT tol 1e-6, every OCP interval of 20 ms)
told θ_nom (with --expert-told nom,true also the instance's true θ: the expert's own adaptation,
the most a G̃ that imitates it can bring; with --experts banded the expert whose OCP keeps
every input within the robot's ±0.1 N·m clip around its LQR); the deployed LQR (reference §5.2 gains) every 6 ms;
each --model at its card's period and structure, told θ_nom and θ_nom + f (θ_true − θ_nom) for
each --fractions f (1: the true θ). Per episode: the bounded reward
(−1 on a crash), the paper's R, crash, time upright [s], max |ω_R| [rad/s], max |roll|, |pitch|
[rad], settled yaw error [rad]; then the means over the instances and the ratios to the expert
on the plants it ran, and each told θ's gain over θ_nom paired per instance with a bootstrap
interval. The MPC costs ~70 ms per step on the nominal plant and up to ~340 ms on a
random instance whose turn spins the reaction wheel up (measured on 2 shared cores), so ~1.5 min
for a nominal and ~6 min for a random 22 s episode: size --expert-instances to the time at hand
(the defaults, 10 instances and the expert on 2 of them, take ~15–20 min).

    nice -n 10 .venv/bin/python bench/wheelbot_expert.py [--instances 10] [--expert-instances 2]
        [--model DIR ...] [--seed 0] [--duration 22] [--expert-told nom,true] [--fractions 0.25,0.5,1]
        [--experts plain,banded]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workers.model_card import load_model_card
from workers.mpc import MpcPolicy
from workers.ocp import ParametricOcp
from workers.plant import Plant
from workers.policy import AmpcPolicy
from workers.systems import get_system
from workers.systems.wheelbot import CONTROL_PERIOD

_spec = importlib.util.spec_from_file_location("simulation_study", Path(__file__).with_name("simulation_study.py"))
study = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(study)  # type: ignore[union-attr]

EXPERT_TOL = 1e-6
"""IPOPT tol of the expert in closed loop: the sensitivities' 1e-10 buys nothing for u*_0 here."""


@dataclass(frozen=True)
class Row:
    """One episode's figures."""

    controller: str
    plant: str
    told: str
    dt_ms: float
    reward: float
    paper_reward: float
    crashed: bool
    upright_s: float
    max_omega_r: float
    max_tilt: float
    settled_yaw_error: float
    ms_per_step: float


def _episode(
    controller: str,
    plant_name: str,
    told: str,
    plant: Plant,
    policy: Callable[[np.ndarray], np.ndarray],
    duration: float,
) -> Row:
    system = plant.system
    task = system.task()
    t0 = time.perf_counter()
    ep = task.run(plant, policy, duration_s=duration)
    wall = time.perf_counter() - t0
    outcome, metrics = task.outcome(ep), task.metrics(ep)
    finite = ep.states[np.all(np.isfinite(ep.states), axis=1)]
    # progress on stderr: an expert episode takes minutes
    print(
        f"{controller} on {plant_name} told {told}: {outcome.reward:.3f} in {wall:.0f} s", file=sys.stderr, flush=True
    )
    return Row(
        controller,
        plant_name,
        told,
        plant.control_dt * 1e3,
        outcome.reward,
        metrics["paper_reward"],
        outcome.crashed,
        metrics["upright_s"],
        float(np.max(np.abs(finite[:, 9]))),
        float(np.max(np.abs(finite[:, 1:3]))),
        metrics["settled_yaw_error"],
        1e3 * wall / max(1, len(ep.inputs)),
    )


def _print_rows(title: str, rows: list[Row]) -> None:
    print(f"\n-- {title} --")
    print(
        f"{'controller':<28} {'plant':<8} {'told':<6} {'dt ms':>5} {'reward':>8} {'R paper':>9} {'crash':>5} "
        f"{'up s':>6} {'max|wR|':>8} {'max tilt':>8} {'yaw err':>8} {'ms/step':>8}"
    )
    for r in rows:
        print(
            f"{r.controller:<28} {r.plant:<8} {r.told:<6} {r.dt_ms:5.0f} {r.reward:8.3f} {r.paper_reward:9.3f} "
            f"{'yes' if r.crashed else 'no':>5} {r.upright_s:6.2f} {r.max_omega_r:8.1f} {r.max_tilt:8.3f} "
            f"{r.settled_yaw_error:8.3f} {r.ms_per_step:8.2f}"
        )


def _summary(rows: list[Row]) -> str:
    rew = np.array([r.reward for r in rows])
    return (
        f"reward mean {rew.mean():7.3f} min {rew.min():7.3f}, crashes {sum(r.crashed for r in rows)}/{len(rows)}, "
        f"upright mean {np.mean([r.upright_s for r in rows]):5.2f} s, max|wR| {max(r.max_omega_r for r in rows):6.1f}, "
        f"max tilt {max(r.max_tilt for r in rows):.3f}"
    )


def _told_label(fraction: float) -> str:
    return "true" if fraction == 1 else f"f={fraction:g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=10, help="random plant instances for the LQR and the models")
    ap.add_argument("--expert-instances", type=int, default=2, help="of those, how many the MPC runs too (~6 min each)")
    ap.add_argument("--model", type=Path, action="append", default=[], help="a wheelbot model directory (repeatable)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random instances")
    ap.add_argument("--duration", type=float, default=None, help="episode length [s]; default the task's 22 s")
    ap.add_argument(
        "--expert-told",
        default="nom",
        choices=("nom", "nom,true"),
        help="θ the MPC is told on the random instances: nom, or both (its own adaptation, the ceiling of G̃'s)",
    )
    ap.add_argument(
        "--fractions",
        default="1",
        help="comma-separated f: the models are also told θ_nom + f (θ_true − θ_nom) (1 = the true θ)",
    )
    ap.add_argument(
        "--experts",
        default="plain",
        choices=("plain", "banded", "plain,banded"),
        help="banded: the expert whose OCP plans within the robot's clip around its LQR (OcpSettings.bound_residual)",
    )
    args = ap.parse_args()
    fractions = [float(f) for f in args.fractions.split(",")]
    if any(not 0 < f <= 1 for f in fractions):
        ap.error("--fractions: each f must be in (0, 1]")
    warnings.filterwarnings("ignore")
    system = get_system("wheelbot")
    duration = args.duration or system.task().duration_s
    rng = np.random.default_rng(args.seed)
    instances = [system.random_instance(rng) for _ in range(args.instances)]
    plants = [("nominal", system.theta_nominal)] + [(f"#{i}", th) for i, th in enumerate(instances)]
    n_expert = 1 + min(args.expert_instances, args.instances)
    cards = [(str(m), load_model_card(m, "wheelbot")) for m in args.model]
    t_start = time.perf_counter()
    print(
        f"== wheelbot task ({duration:g} s): nominal plant + {args.instances} random instances (seed {args.seed}); "
        f"the expert on the nominal plant + {n_expert - 1} =="
    )

    results: dict[str, list[Row]] = {}
    fallbacks = []
    experts = {"plain": ("expert", "expert (MPC, 20 ms)", False)}
    experts["banded"] = ("banded expert", "banded expert (MPC, 20 ms)", True)
    for key, label, banded in (experts[e] for e in args.experts.split(",")):
        ocp = ParametricOcp(
            system, system.ocp_settings.model_copy(update={"ipopt_tol": EXPERT_TOL, "bound_residual": banded})
        )
        for told in args.expert_told.split(","):
            # on the nominal plant the true θ is θ_nom: told it once
            for name, theta in plants[:n_expert] if told == "nom" else plants[1:n_expert]:
                mpc = MpcPolicy(ocp, theta if told == "true" else None)
                row = _episode(label, name, told, Plant(system, theta, ocp.settings.dt), mpc, duration)
                results.setdefault(key if told == "nom" else f"{key}|true", []).append(row)
                fallbacks.append(mpc.fallbacks)
    for name, theta in plants:
        plant = Plant(system, theta, CONTROL_PERIOD)
        results.setdefault("lqr", []).append(
            _episode("deployed LQR alone (6 ms)", name, "-", plant, system.deployed_lqr_input, duration)
        )
    for path, card in cards:
        policy = AmpcPolicy(card)
        label = f"{Path(path).name} ({card.structure.kind})"
        for name, theta in plants:
            plant = Plant(system, theta, card.control_dt)
            told_as = [("nom", None)] + [
                (_told_label(f), system.theta_nominal + f * (plant.theta - system.theta_nominal)) for f in fractions
            ]
            for told, th in told_as:
                row = _episode(label, name, told, plant, lambda s, th=th, pol=policy: pol(s, th), duration)
                results.setdefault(f"{path}|{told}", []).append(row)

    for key, rows in results.items():
        _print_rows(key, rows)
    print(f"\nexpert: {sum(fallbacks)} multi-start fallbacks in {len(fallbacks)} episodes")
    print("\n-- summaries (nominal plant + instances) --")
    for key, rows in results.items():
        print(f"{key:<40} {_summary(rows)}")
    print("\n-- adaptation: told θ minus told θ_nom, paired per random instance (mean, bootstrap 95 %) --")
    for key, rows in results.items():
        if "|" not in key or key.endswith("|nom"):
            continue
        head = key.rsplit("|", 1)[0]
        base_key = head if head in results else f"{head}|nom"
        base = {r.plant: r.reward for r in results[base_key]}
        # the nominal plant is told θ_nom either way
        gain = np.array([r.reward - base[r.plant] for r in rows if r.plant != "nominal" and r.plant in base])
        if len(gain):
            lo, hi = study.paired_bootstrap(gain, rng)
            print(
                f"{key:<40} {gain.mean():+7.3f} [{lo:+.3f}, {hi:+.3f}] over {len(gain)} instances, "
                f"ahead on {int(np.sum(gain > 0))}, behind on {int(np.sum(gain < 0))}"
            )
    print("\n-- ratios to the expert on the plants both ran (reward: expert / controller, 1 = as good; upright) --")
    # the first expert run, told θ_nom, is the yardstick
    expert = {r.plant: r for r in results[experts[args.experts.split(",")[0]][0]]}
    for key, rows in results.items():
        same = [r for r in rows if r.plant in expert]
        reward = np.mean([r.reward for r in same])
        e_reward = np.mean([expert[r.plant].reward for r in same])
        ratio = e_reward / reward if reward != 0 else float("inf")
        upright = np.mean([r.upright_s for r in same]) / np.mean([expert[r.plant].upright_s for r in same])
        print(f"{key:<40} reward {reward:7.3f} vs {e_reward:7.3f}: ratio {ratio:5.2f}; upright {upright:5.2f}")
    print(f"\nwall {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
