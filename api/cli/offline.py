"""The commands that run without the service: solve one OCP, synthesise, write a training view,
train, and a simulated robot against a study."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from api.cli.checks import check_ray, missing_or_file, output_dir
from api.options import settings_from_args
from workers.errors import (
    InvalidInputError,
)
from workers.job import JobSpec, Sampling
from workers.systems import SolverOverrides, get_system
from workers.training.settings import TrainingSettings


def cmd_solve(args: argparse.Namespace) -> int:
    from workers.ocp import ParametricOcp
    from workers.sample import solve_sample

    system = get_system(args.system)
    x0 = system.validate_state(args.x0, "--x0")
    theta = system.theta_from_mapping(dict(args.theta))
    res = solve_sample(ParametricOcp(system), x0, args.seed, check_fd=args.check, theta=theta)
    out = {
        "system": system.name,
        "x0": x0.tolist(),
        "theta": dict(zip(system.parameter_names, theta.tolist(), strict=True)),
        "status": res.status.value,
        "ipopt_status": res.ipopt_status,
        "cost": res.cost,
        "iterations": res.iterations,
        "starts_used": res.starts_used,
        "solve_time_s": res.solve_time_s,
        "sensitivity_time_s": res.sensitivity_time_s,
        "kkt_residual": res.kkt_residual,
        "licq": res.licq,
        "strict_complementarity": res.strict_complementarity,
        "second_order": res.second_order,
        "n_active": res.n_active,
        "n_weakly_active": res.n_weakly_active,
        "fd_checked": res.fd_checked,
        "fd_max_rel_error": res.fd_max_rel_error,
        "u_opt": None if res.u_opt is None else res.u_opt.tolist(),
        "du_dtheta": None if res.du_dtheta is None else res.du_dtheta.tolist(),
        "error": res.error,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"status {out['status']} (IPOPT {res.ipopt_status}), cost {res.cost}, {res.starts_used} starts, "
            f"{res.iterations} iterations, {res.solve_time_s * 1e3:.1f} ms"
        )
        if res.u_opt is not None:
            print(f"u0 = {res.u_opt[0].tolist()} V")
        if res.du_dtheta is not None:
            print(
                "du0/dtheta = "
                + ", ".join(f"{n}: {v:.4g}" for n, v in zip(system.parameter_names, res.du_dtheta[0, 0], strict=True))
            )
        if res.fd_checked:
            print(f"finite-difference check: max relative error {res.fd_max_rel_error:.2e}")
    return 0 if res.status.value in ("ok", "degenerate") else 1


def cmd_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.dataset_store import Dataset
    from services.synthesis import init_ray, run_synthesis

    if (args.region_lower is None) != (args.region_upper is None):
        raise InvalidInputError("region", "--region-lower and --region-upper go together")
    region = None if args.region_lower is None else (tuple(args.region_lower), tuple(args.region_upper))
    out = output_dir(args.out, "--out")
    sampling = settings_from_args(Sampling, args)
    spec = JobSpec(
        args.system,
        sampling.samples,
        **sampling.model_dump(exclude={"samples"}),
        region=region,
        policy_model=None if args.policy_model is None else str(Path(args.policy_model).resolve()),
        solver_options=settings_from_args(SolverOverrides, args).given(),
    )
    spec.validate()
    job_id = out.resolve().name
    Dataset(out).create_or_verify(job_id, spec)  # refuse a mismatching directory before starting Ray
    check_ray(args.ray_address)
    init_ray(args.ray_address, num_cpus=args.workers)
    bar = None if args.no_progress else tqdm(total=spec.samples, unit="sample", dynamic_ncols=True)

    def show(p) -> None:
        if bar is None:
            return
        bar.n = p.samples_done
        bar.set_postfix(
            accepted=p.accepted, failed=p.failed, shards=f"{p.shards_done}/{p.shards_total}", rate=f"{p.rate:.2f}/s"
        )
        bar.refresh()

    progress = run_synthesis(job_id, spec, out, max_in_flight=args.workers, on_progress=show)
    if bar is not None:
        bar.close()
    print(
        f"dataset {out.resolve()}: {progress.samples_done} samples, {progress.accepted} accepted (ok), "
        f"{progress.shards_done} shards"
    )
    return 0


def cmd_training_view(args: argparse.Namespace) -> int:
    from services.dataset_store import write_training_view

    if not args.dataset.is_dir():
        raise InvalidInputError(
            "--dataset", f"{args.dataset} is not a dataset directory ({missing_or_file(args.dataset)})"
        )
    entry = write_training_view(args.dataset, args.out)
    print(f"training view {args.out.resolve()}: {entry.n_rows} ok rows, {entry.size_bytes / 1e6:.1f} MB")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from services.model_store import train_validate_save
    from services.training_data import load_training_data
    from workers.model_card import load_model_card

    settings = settings_from_args(TrainingSettings, args)  # refused before any data is read
    for d in args.dataset:
        if not d.is_dir():
            raise InvalidInputError("--dataset", f"{d} is not a dataset directory ({missing_or_file(d)})")
    out = output_dir(args.out, "--out")  # before the training, not after it
    init = None if args.init_model is None else args.init_model.resolve()
    if init is not None:
        load_model_card(init, field="--init-model")  # a wrong path is refused before any data is read
    data = load_training_data([d.resolve() for d in args.dataset])
    if init is not None:
        load_model_card(init, data.metadata["system"], field="--init-model")

    def show(rec: dict) -> None:
        if rec["epoch"] % 25 == 0:
            print(
                f"{rec['network']:<12} epoch {rec['epoch']:4d}  train {rec['train_loss']:.4f}  "
                f"val {rec['val_loss']:.4f}",
                flush=True,
            )

    if args.seeds and len(args.seeds) > 1:
        card, path = _train_and_select(data, settings, args.seeds, out, show, init)
    else:
        settings = settings.model_copy(update={"seed": args.seeds[0]}) if args.seeds else settings
        card, path = train_validate_save(data, settings, out, on_epoch=show, init_model=init)
    print(json.dumps({"model": str(path), "metrics": card.metrics, "validation": card.validation}, indent=2))
    return 0


def _train_and_select(
    data, settings: TrainingSettings, seeds: list[int], out: Path, show, init: Path | None = None
) -> tuple:
    """One model per seed (beside ``out``, then removed), the one the selection instances rank first
    (:func:`workers.campaign.selection_score` on the system's campaign targets, but the nominal
    margin, which would need the expert's episodes) saved in ``out`` with its closed-loop
    validation on the test instances and each seed's selection figures."""
    import shutil
    from dataclasses import replace

    import torch

    from services.model_store import save_model, train_validate_save
    from workers.campaign import SELECTION, evaluate_set, selection_score
    from workers.systems import get_system
    from workers.training import validate_closed_loop

    places = {seed: out.parent / f".{out.name}.seed{seed}" for seed in seeds}
    cards, figures = {}, {}
    targets = get_system(data.metadata["system"]).campaign_targets.model_copy(update={"nominal_margin": None})
    try:
        for seed in seeds:
            only = settings.model_copy(update={"seed": seed, "validation_instances": 0})
            cards[seed], _ = train_validate_save(data, only, places[seed], on_epoch=show, init_model=init)
            n = max(1, settings.validation_instances)
            figures[seed] = evaluate_set(cards[seed], 0, SELECTION, n).figures()
            print(f"seed {seed}: selection score {selection_score(figures[seed], targets):.4f}", flush=True)
        chosen = max(seeds, key=lambda k: selection_score(figures[k], targets))
        card, where = cards[chosen], places[chosen]
        validation = {}
        if settings.validation_instances > 0:
            validation = validate_closed_loop(card, settings.model_copy(update={"seed": chosen}).validation())
        selection = {"instance_set": "selection", "chosen_seed": chosen, "figures": {str(k): figures[k] for k in seeds}}
        card = replace(card, validation={**validation, "selection": selection})
        return card, save_model(card, torch.load(where / "weights.pt", weights_only=True), out)
    finally:
        for where in places.values():
            shutil.rmtree(where, ignore_errors=True)


def cmd_robot_sim(args: argparse.Namespace) -> int:
    from api.client import TuningClient, load_policy
    from workers.robot_sim import SimulatedRobot

    client_id = args.client_id or f"robot-sim-{'nominal' if args.nominal else args.instance_seed}"
    with TuningClient(args.url, args.study, client_id, token=args.token) as client:
        if args.model is not None:
            source, policy = str(args.model), load_policy(args.model)
        else:
            model_id, policy = client.study_policy()
            source = f"model {model_id}"
        robot = SimulatedRobot(
            policy,
            instance_seed=None if args.nominal else args.instance_seed,
            noisy=not args.deterministic,
            noise_seed=args.noise_seed,
        )
        for _ in range(args.episodes):
            trial = client.ask()
            if set(trial.theta) != set(policy.parameter_names):
                # the trial's lease runs out on the server: nothing is told for a wrong model
                raise InvalidInputError(
                    "--model",
                    f"{source} is a {policy.card.system} policy with parameters "
                    f"{', '.join(policy.parameter_names)}; study {args.study} tunes {', '.join(trial.theta)}",
                )
            result = robot.run(trial.theta)
            if result.crashed:
                client.tell_failed(trial.trial_id, result.reason or "crashed")
            else:
                client.tell(trial.trial_id, result.reward)
            print(
                json.dumps(
                    {
                        "trial_id": trial.trial_id,
                        "reward": result.reward,
                        "crashed": result.crashed,
                        "theta": trial.theta,
                    }
                ),
                flush=True,
            )
    return 0
