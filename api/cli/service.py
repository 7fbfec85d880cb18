"""The commands that run or manage the service: serve, the training service, access tokens."""

from __future__ import annotations

import argparse
import sys

from api.cli.checks import check_ray, data_dir, database, output_dir
from workers.errors import (
    InvalidInputError,
)


def cmd_token(args: argparse.Namespace) -> int:
    from api.settings import EnvSettings
    from services.job_store import JobStore
    from services.tokens import TokenStore

    settings = EnvSettings().with_flags(args).service()  # PAAMPC_DATABASE_URL, or the flag
    data_dir(settings.data_dir)
    with database(settings.resolved_database_url):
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

    with database(settings.resolved_database_url):
        jobs = JobStore(settings.resolved_database_url)
    try:
        return TokenStore(jobs).count_admin()
    finally:
        jobs.engine.dispose()


def cmd_serve(args: argparse.Namespace) -> int:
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
    output_dir(settings.store_root, "--store")  # reject an unsupported store before starting anything
    if env.host not in LOOPBACK and not env.auth:
        raise InvalidInputError(
            "--host",
            f"{env.host} is reachable from other machines: run with --auth "
            "(and an admin token from `paampc token create --scope admin`)",
        )
    data_dir(settings.data_dir)  # made once the arguments are known to be good
    check_ray(settings.ray_address)
    if env.auth and _admin_tokens(settings) == 0:
        raise InvalidInputError(
            "--auth",
            f"needs at least one admin token: `paampc token create --scope admin --data-dir {env.data_dir}`",
        )
    with database(settings.resolved_database_url):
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
        # the access log (a line per request, uvicorn.access) at info, uvicorn's own chatter at
        # warning, both through the handler above (stderr). Set here, not by uvicorn: its
        # log_level would set uvicorn.access to warning too, and its log_config the handlers.
        logging.getLogger("uvicorn").setLevel(logging.WARNING)
        logging.getLogger("uvicorn.access").setLevel(logging.INFO)
        uvicorn.run(app, host=env.host, port=env.port, log_config=None, log_level=None, access_log=env.access_log)
    except KeyboardInterrupt:  # uvicorn re-raises the captured Ctrl-C after its graceful shutdown
        pass
    finally:
        service.close()
        log.info("stopped; running shards were queued again")
    return 0


def cmd_training_service(args: argparse.Namespace) -> int:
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
    data_dir(settings.data_dir)
    check_ray(settings.ray_address)  # before the database, whose migrations log
    with database(settings.resolved_database_url):
        jobs = JobStore(settings.resolved_database_url)
    init_ray(settings.ray_address, num_cpus=env.num_cpus)
    runner = TrainingRunner(TrainingStore(jobs), max_attempts=env.max_attempts or 2, slots=env.max_trainings)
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
