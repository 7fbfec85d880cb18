"""The ``paampc`` command line: solve one OCP, synthesise a dataset, run the service.

Every command ends an error with one line ``paampc: error: ...`` on stderr and exit status 2
where it could not start (a bad argument, a missing or unreadable file, an unreachable service
or database), 1 where a run that started failed, 130 on Ctrl-C; ``PAAMPC_DEBUG=1`` shows the
traceback of an unexpected error as well.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from api.options import add_settings_options, settings_from_args
from workers.errors import (
    AuthenticationError,
    DatasetError,
    InvalidInputError,
    NotFoundError,
    PaampcError,
    PermissionDeniedError,
    ServiceUnavailableError,
)
from workers.job import JobSpec, Sampling
from workers.systems import SolverOverrides, get_system, system_names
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


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="paampc", description=__doc__.splitlines()[0])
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


def _cmd_solve(args: argparse.Namespace) -> int:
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


def _cmd_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.dataset_store import Dataset
    from services.synthesis import init_ray, run_synthesis

    if (args.region_lower is None) != (args.region_upper is None):
        raise InvalidInputError("region", "--region-lower and --region-upper go together")
    region = None if args.region_lower is None else (tuple(args.region_lower), tuple(args.region_upper))
    out = _output_dir(args.out, "--out")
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
    _check_ray(args.ray_address)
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


def _cmd_training_view(args: argparse.Namespace) -> int:
    from services.dataset_store import write_training_view

    if not args.dataset.is_dir():
        raise InvalidInputError(
            "--dataset", f"{args.dataset} is not a dataset directory ({_missing_or_file(args.dataset)})"
        )
    entry = write_training_view(args.dataset, args.out)
    print(f"training view {args.out.resolve()}: {entry.n_rows} ok rows, {entry.size_bytes / 1e6:.1f} MB")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from services.model_store import train_validate_save
    from services.training_data import load_training_data

    settings = settings_from_args(TrainingSettings, args)  # refused before any data is read
    for d in args.dataset:
        if not d.is_dir():
            raise InvalidInputError("--dataset", f"{d} is not a dataset directory ({_missing_or_file(d)})")
    out = _output_dir(args.out, "--out")  # before the training, not after it
    data = load_training_data([d.resolve() for d in args.dataset])

    def show(rec: dict) -> None:
        if rec["epoch"] % 25 == 0:
            print(
                f"{rec['network']:<12} epoch {rec['epoch']:4d}  train {rec['train_loss']:.4f}  "
                f"val {rec['val_loss']:.4f}",
                flush=True,
            )

    card, path = train_validate_save(data, settings, out, on_epoch=show)
    print(json.dumps({"model": str(path), "metrics": card.metrics, "validation": card.validation}, indent=2))
    return 0


def _cmd_robot_sim(args: argparse.Namespace) -> int:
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


def _cmd_token(args: argparse.Namespace) -> int:
    from api.settings import EnvSettings
    from services.job_store import JobStore
    from services.tokens import TokenStore

    settings = EnvSettings().with_flags(args).service()  # PAAMPC_DATABASE_URL, or the flag
    _data_dir(settings.data_dir)
    with _database(settings.resolved_database_url):
        jobs = JobStore(settings.resolved_database_url)
    store = TokenStore(jobs)
    try:
        if args.token_command == "list":
            for row in store.list():
                scope = row.scope + (f":{row.study_id}" if row.study_id else "")
                state = f"revoked {row.revoked_at:%Y-%m-%d %H:%M}" if row.revoked_at else "active"
                print(f"{row.id}  {scope:<24}  {state:<24}  {row.name}")
            return 0
        if args.token_command == "revoke":
            row = store.revoke(args.token_id)
            print(f"token {row.id} ({row.name}) revoked", file=sys.stderr)
            return 0
        row, token = store.create(args.scope, args.name, args.study)
    finally:
        jobs.engine.dispose()
    print(token)
    scope = row.scope + (f" on study {row.study_id}" if row.study_id else "")
    print(f"token {row.id} ({scope}); shown once, stored only as a hash", file=sys.stderr)
    return 0


LOOPBACK = ("127.0.0.1", "localhost", "::1")


def _admin_tokens(settings) -> int:
    from services.job_store import JobStore
    from services.tokens import TokenStore

    with _database(settings.resolved_database_url):
        jobs = JobStore(settings.resolved_database_url)
    try:
        return TokenStore(jobs).count_admin()
    finally:
        jobs.engine.dispose()


def _cmd_serve(args: argparse.Namespace) -> int:
    import logging

    import uvicorn

    from api.app import create_app
    from api.schemas import JobCreate
    from api.settings import EnvSettings, redacted
    from services.service import SynthesisService

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("paampc.serve")
    env = EnvSettings().with_flags(args)
    settings = env.service(run_training=not args.no_training)
    _output_dir(settings.store_root, "--store")  # reject an unsupported store before starting anything
    if env.host not in LOOPBACK and not env.auth:
        raise InvalidInputError(
            "--host",
            f"{env.host} is reachable from other machines: run with --auth "
            "(and an admin token from `paampc token create --scope admin`)",
        )
    _data_dir(settings.data_dir)  # made once the arguments are known to be good
    _check_ray(settings.ray_address)
    if env.auth and _admin_tokens(settings) == 0:
        raise InvalidInputError(
            "--auth",
            f"needs at least one admin token: `paampc token create --scope admin --data-dir {env.data_dir}`",
        )
    with _database(settings.resolved_database_url):
        service = SynthesisService(settings)
    url = f"http://{env.host}:{env.port}"
    log.info("job store: %s", redacted(settings.resolved_database_url))
    log.info("dataset store: %s", service.store_root)
    log.info("ray: %s", settings.ray_address or "local instance")
    if args.demo:
        demo = JobCreate(system="cartpole", samples=100, shard_size=10, seed=0)
        job, _ = service.jobs.create_job(demo.to_spec(), str(service.store_root), "paampc-demo-v1")
        log.info("demo job %s: %s/api/v1/jobs/%s", job.id, url, job.id)
    log.info("dashboard %s/ · API %s/api/v1 (docs %s/docs); Ctrl-C stops and re-queues running shards", url, url, url)
    try:
        if not env.auth:
            log.warning("running open, without authentication, for a single user on %s", env.host)
        app = create_app(service=service, auth_required=env.auth)
        # the access log (a line per request, uvicorn.access) at info; uvicorn's own chatter at warning
        logging.getLogger("uvicorn.access").setLevel(logging.INFO)
        uvicorn.run(app, host=env.host, port=env.port, log_level="warning", access_log=env.access_log)
    except KeyboardInterrupt:  # uvicorn re-raises the captured Ctrl-C after its graceful shutdown
        pass
    finally:
        service.close()
        log.info("stopped; running shards were queued again")
    return 0


def _cmd_training_service(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading

    from api.settings import EnvSettings, redacted
    from services.job_store import JobStore
    from services.leader import LeaderElection
    from services.synthesis import init_ray
    from services.training_service import TrainingRunner, TrainingStore

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("paampc.training-service")
    env = EnvSettings().with_flags(args)
    settings = env.service()
    _data_dir(settings.data_dir)
    _check_ray(settings.ray_address)  # before the database, whose migrations log
    with _database(settings.resolved_database_url):
        jobs = JobStore(settings.resolved_database_url)
    init_ray(settings.ray_address, num_cpus=env.num_cpus)
    runner = TrainingRunner(TrainingStore(jobs), max_attempts=env.max_attempts or 2)
    # one runner per database at a time; another training service waits as a standby
    lease = LeaderElection(jobs.engine, "training", runner.start, runner.stop)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    lease.start()
    log.info(
        "training service on %s; ray: %s", redacted(settings.resolved_database_url), settings.ray_address or "local"
    )
    stop.wait()
    lease.stop()
    jobs.engine.dispose()
    log.info("stopped; a running training was queued again")
    return 0


def _missing_or_file(path: Path) -> str:
    return "a file" if path.exists() else "no such directory"


def _output_dir(path: Path, option: str) -> Path:
    """A directory to write: refused before any work where a file stands in its place."""
    if path.exists() and not path.is_dir():
        raise InvalidInputError(option, f"{path} is a file, not a directory")
    return path


def _data_dir(path: Path) -> Path:
    """--data-dir, created where it is missing (the SQLite file lives below it)."""
    _output_dir(path, "--data-dir")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError("--data-dir", f"cannot create {path}: {exc.strerror or exc}") from None
    return path


@contextmanager
def _database(url: str) -> Iterator[None]:
    """Opening the job store: SQLAlchemy's errors become paampc's (a malformed URL is a bad
    --database-url, a database that does not answer an unreachable service)."""
    import sqlalchemy.exc
    from sqlalchemy.engine import make_url

    try:
        yield
    except sqlalchemy.exc.ArgumentError as exc:  # no such dialect, or not a URL at all
        raise InvalidInputError("--database-url", _one_line(exc)) from None
    except (sqlalchemy.exc.OperationalError, sqlalchemy.exc.InterfaceError) as exc:
        shown = make_url(url).render_as_string(hide_password=True)
        raise ServiceUnavailableError("database", shown, _one_line(exc.orig or exc)) from None


def _check_ray(address: str | None) -> None:
    """Fails at once where nothing listens on the Ray address: ray.init retries it for minutes.

    Only HOST:PORT and ray://HOST:PORT are probed; anything else ("auto", none) is Ray's to judge.
    """
    address = address or os.environ.get("RAY_ADDRESS")
    host, _, port = (address or "").removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as exc:
        raise ServiceUnavailableError("Ray cluster", str(address), exc.strerror or str(exc)) from None


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


_CANNOT_START = (
    InvalidInputError,
    DatasetError,
    NotFoundError,
    ServiceUnavailableError,
    AuthenticationError,
    PermissionDeniedError,
)
"""Errors that mean the command could not start: the user fixes an argument, a file or a service."""


def _exit_status(exc: PaampcError) -> int:
    """The one mapping of errors to exit statuses: 2 where the command could not start, 1 where
    a run that started failed."""
    from api.client import TuningError

    if isinstance(exc, TuningError):  # the service refused the request (4xx) or failed (5xx)
        return 1 if exc.retryable else 2
    return 2 if isinstance(exc, _CANNOT_START) else 1


COMMANDS = {
    "solve": _cmd_solve,
    "synth": _cmd_synth,
    "training-view": _cmd_training_view,
    "train": _cmd_train,
    "robot-sim": _cmd_robot_sim,
    "token": _cmd_token,
    "serve": _cmd_serve,
    "training-service": _cmd_training_service,
}


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("paampc: error: interrupted", file=sys.stderr)
        return 130
    except PaampcError as exc:
        print(f"paampc: error: {_one_line(exc)}", file=sys.stderr)
        return _exit_status(exc)
    except Exception as exc:  # a bug: still one line, the traceback on request
        if os.environ.get("PAAMPC_DEBUG"):
            raise
        print(
            f"paampc: error: unexpected {type(exc).__name__}: {_one_line(exc)} (PAAMPC_DEBUG=1 shows where)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
