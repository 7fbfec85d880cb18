"""The ``paampc`` argument parser: every subcommand and option (settings classes' options derived
by :mod:`api.options`)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from api.cli.campaign import add_campaign_parser
from api.options import add_settings_options
from workers.job import Sampling
from workers.settings import INT32_MAX
from workers.systems import SolverOverrides, system_names
from workers.training.settings import TrainingSettings


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own exit code 2; one line like every other error
        self.exit(2, f"paampc: error: {message} (see {self.prog} --help)\n")


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"values must be finite, got {text!r}")
    return values


def _assignment(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"value of {name!r} is not a number: {value!r}") from None


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _seed_list(text: str) -> list[int]:
    try:
        seeds = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated seeds, got {text!r}") from None
    if any(not 0 <= v <= INT32_MAX for v in seeds) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct seeds in [0, {INT32_MAX}], got {text!r}")
    return seeds


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="paampc", description="Solve one OCP, synthesise a dataset, train, run the service.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    solve = sub.add_parser("solve", help="solve one OCP and print u*, ∂u*/∂θ and solver figures")
    solve.add_argument("--system", default="cartpole", choices=system_names())
    solve.add_argument(
        "--x0", type=_floats, required=True, help="initial state, comma-separated, in the order of the system's states"
    )
    solve.add_argument(
        "--theta",
        type=_assignment,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override an MPC parameter (repeatable)",
    )
    solve.add_argument("--seed", type=int, default=0, help="seed of the multi-start")
    solve.add_argument("--check", action="store_true", help="also compare ∂u*/∂θ with finite differences")
    solve.add_argument("--json", action="store_true", help="print JSON (default: a short summary)")

    synth = sub.add_parser("synth", help="synthesise a dataset of OCP solutions on Ray")
    synth.add_argument("--system", default="cartpole", choices=system_names())
    synth.add_argument("--workers", type=_positive_int, default=2, help="shards in flight (CPUs of a local Ray)")
    synth.add_argument("--out", type=Path, required=True, help="dataset directory (resumed if it exists)")
    synth.add_argument(
        "--policy-model", help="--sampling policy or task: the model directory whose policy drives the runs"
    )
    synth.add_argument("--region-lower", type=_floats, help="lower corner of the sampling box")
    synth.add_argument("--region-upper", type=_floats, help="upper corner of the sampling box")
    synth.add_argument("--ray-address", default=None, help="join this Ray cluster (default: $RAY_ADDRESS or local)")
    synth.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_settings_options(synth, Sampling)
    add_settings_options(synth, SolverOverrides)

    view = sub.add_parser(
        "training-view", help="a compact float32 copy of a dataset's ok rows, only what training reads (to commit)"
    )
    view.add_argument("--dataset", type=Path, required=True, help="dataset directory (its committed shards)")
    view.add_argument("--out", type=Path, required=True, help="the view's directory (new); train on it with --dataset")

    tr = sub.add_parser("train", help="train the two networks on a dataset and validate them in closed loop")
    tr.add_argument(
        "--dataset",
        type=Path,
        required=True,
        action="append",
        help="dataset directory (committed shards are used); repeat to train on several",
    )
    tr.add_argument("--out", type=Path, required=True, help="model directory to write")
    tr.add_argument(
        "--init-model",
        type=Path,
        default=None,
        help="a model directory (or its model.json) of the same system and networks to start from: a warm start "
        "with its weights and normalisation (fewer --epochs suffice)",
    )
    tr.add_argument(
        "--seeds",
        type=_seed_list,
        default=None,
        metavar="A,B,…",
        help="train one model per seed and keep the one the selection instances rank first; its card's "
        "figures are on the test instances, which no choice saw (overrides --seed)",
    )
    add_settings_options(tr, TrainingSettings, aliases={"validation_instances": "--instances"})

    robot = sub.add_parser("robot-sim", help="a simulated robot (the model's system) that runs episodes for a study")
    robot.add_argument("--study", required=True, help="study id")
    robot.add_argument("--url", default="http://127.0.0.1:8000", help="the service")
    robot.add_argument("--instance-seed", type=int, default=0, help="seed of the random system instance")
    robot.add_argument("--nominal", action="store_true", help="use the nominal plant instead of a random one")
    robot.add_argument("--episodes", type=_positive_int, default=1)
    robot.add_argument(
        "--model",
        type=Path,
        default=None,
        help="model directory of the study's system (default: the study's model from the service, else the "
        "service's shipped model of the study's system)",
    )
    robot.add_argument(
        "--deterministic",
        action="store_true",
        help="noise-free episodes (no start spread, measurement or input noise); default: the system's noise",
    )
    robot.add_argument(
        "--noise-seed", type=int, default=None, help="seed of the episodes' noise (default: the instance seed)"
    )
    robot.add_argument("--client-id", default=None, help="default: robot-sim-<instance seed>")
    robot.add_argument("--token", default=None)

    serve = sub.add_parser("serve", help="run the REST API, the scheduler and (by default) a local Ray instance")
    # every flag of serve and training-service overrides its PAAMPC_* variable (api.settings)
    serve.add_argument("--host", default=None, help="listen address ($PAAMPC_HOST, default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="listen port ($PAAMPC_PORT, default 8000)")
    serve.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="embedded defaults live here: paampc.db and datasets/ ($PAAMPC_DATA_DIR, default ./paampc-data)",
    )
    serve.add_argument(
        "--database-url",
        default=None,
        help="SQLAlchemy URL (default: $PAAMPC_DATABASE_URL, else SQLite under --data-dir); a password belongs "
        "in $PAAMPC_DATABASE_URL, not on a command line",
    )
    serve.add_argument("--store", default=None, help="dataset store root shared by all Ray nodes ($PAAMPC_STORE)")
    serve.add_argument(
        "--ray-address", default=None, help="join this Ray cluster ($PAAMPC_RAY_ADDRESS, $RAY_ADDRESS or local)"
    )
    serve.add_argument("--num-cpus", type=_positive_int, default=None, help="CPUs of the local Ray instance")
    serve.add_argument("--max-in-flight", type=_positive_int, default=None, help="shards at once (default: CPUs)")
    serve.add_argument("--max-attempts", type=_positive_int, default=None, help="attempts per shard (default 3)")
    serve.add_argument("--max-trainings", type=_positive_int, default=None, help="trainings at once (default 1)")
    serve.add_argument(
        "--no-access-log", dest="access_log", action="store_false", default=None, help="no log line per request"
    )
    serve.add_argument(
        "--no-training",
        action="store_true",
        help="leave queued trainings to a separate `paampc training-service` on the same database",
    )
    serve.add_argument("--demo", action="store_true", help="submit a small cartpole demo job at start-up (once)")
    serve.add_argument(
        "--auth",
        action="store_true",
        default=None,
        help="($PAAMPC_AUTH) require bearer tokens (needed on any address but loopback; see `paampc token create`)",
    )

    trainer = sub.add_parser(
        "training-service", help="run queued trainings from the job store as Ray tasks (no HTTP; one per deployment)"
    )
    trainer.add_argument("--data-dir", type=Path, default=None, help="$PAAMPC_DATA_DIR, default ./paampc-data")
    trainer.add_argument(
        "--database-url", default=None, help="the API's job store ($PAAMPC_DATABASE_URL, else SQLite under --data-dir)"
    )
    trainer.add_argument(
        "--ray-address", default=None, help="join this Ray cluster ($PAAMPC_RAY_ADDRESS, $RAY_ADDRESS or local)"
    )
    trainer.add_argument("--num-cpus", type=_positive_int, default=None, help="CPUs of a local Ray instance")
    trainer.add_argument("--max-attempts", type=_positive_int, default=None, help="attempts per training (default 2)")
    trainer.add_argument("--max-trainings", type=_positive_int, default=None, help="trainings at once (default 1)")

    add_campaign_parser(sub)

    token = sub.add_parser("token", help="manage access tokens")
    token_sub = token.add_subparsers(dest="token_command", required=True, parser_class=_Parser)
    create = token_sub.add_parser("create", help="create a token and print it (once)")
    create.add_argument("--scope", choices=["admin", "robot"], required=True)
    create.add_argument("--study", default=None, help="the study a robot token may ask and tell on")
    create.add_argument("--name", default="", help="a label (who or which robot)")
    listing = token_sub.add_parser("list", help="list tokens (ids, names, scopes; never the tokens)")
    revoke = token_sub.add_parser("revoke", help="revoke a token by its id; refused from the next request on")
    revoke.add_argument("token_id")
    for p in (create, listing, revoke):
        p.add_argument("--data-dir", type=Path, default=Path("./paampc-data"))
        p.add_argument("--database-url", default=None)
    return parser
