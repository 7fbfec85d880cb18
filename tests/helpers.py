"""Helpers shared by several test modules: the repository root, a fresh PostgreSQL database, a
`paampc serve` subprocess and waiting for it, waiting for a job or a training to reach a state,
and the small job, shard and study records the store and tuning tests build on.

Fixtures live in tests/conftest.py; test modules import what they share from here, never from
one another."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]

POSTGRES_ADMIN_URL = os.environ.get("PAAMPC_TEST_POSTGRES", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")


def fresh_postgres_database(name: str) -> str:
    """Create (or recreate) database ``name`` on the loopback PostgreSQL; returns its URL.

    Skips the calling test, with the reason, when that server cannot be reached: a machine
    without PostgreSQL still runs every SQLite variant."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.exc import OperationalError

    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    except OperationalError as exc:
        reason = str(exc.orig).splitlines()[0]
        pytest.skip(f"PostgreSQL at {admin.url.render_as_string(hide_password=True)} unreachable: {reason}")
    finally:
        admin.dispose()
    return POSTGRES_ADMIN_URL.rsplit("/", 1)[0] + "/" + name


# -- a `paampc serve` subprocess ------------------------------------------------------------------


def free_port() -> int:
    """A port on 127.0.0.1 that was free a moment ago: bound by the OS, then released."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(data_dir: Path, port: int, database_url: str, *extra: str, num_cpus: int = 2) -> subprocess.Popen:
    """``paampc serve`` on ``port`` as its own process group, logging to a file in ``data_dir``
    (the tests' and the benches' one way to start it)."""
    args = [
        sys.executable,
        "-m",
        "api.cli",
        "serve",
        "--data-dir",
        str(data_dir),
        "--port",
        str(port),
        "--num-cpus",
        str(num_cpus),
        "--database-url",
        database_url,
        *extra,
    ]
    log = open(data_dir / f"serve-{time.monotonic_ns()}.log", "w")  # noqa: SIM115 - lives with the process
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    return subprocess.Popen(args, cwd=ROOT, env=env, start_new_session=True, stdout=log, stderr=subprocess.STDOUT)


def wait_up(base: str, proc: subprocess.Popen, timeout: float = 120, ready: bool = False) -> None:
    """Until ``base``'s health check (``ready``: the readiness check, the database too) answers
    200; raises RuntimeError at once if ``proc`` exits first, or at the timeout."""
    deadline = time.monotonic() + timeout
    path = "/api/v1/health/ready" if ready else "/api/v1/health"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError("serve exited")
        try:
            if httpx.get(f"{base}{path}", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError("serve did not come up")


# -- waiting on the API ---------------------------------------------------------------------------


def wait_for(client, job_id: str, states: set[str], timeout: float = 240.0) -> dict:
    """Job ``job_id`` once it is in one of ``states``, polled through ``client`` (a TestClient
    or an httpx.Client with the service's base URL)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/api/v1/jobs/{job_id}").json()
        if job["state"] in states:
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not reach {states}: {job}")


def wait_training(client, tid: str, states: set[str], timeout: float = 300.0) -> dict:
    """Training ``tid`` once it is in one of ``states``, polled through ``client``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        row = client.get(f"/api/v1/trainings/{tid}").json()
        if row["state"] in states:
            return row
        time.sleep(0.2)
    raise AssertionError(row)


# -- records of the job store and the tuning engine -----------------------------------------------


def job_spec(**over):
    """A small cartpole job (5 samples in shards of 2, 2 and 1), with ``over`` changed."""
    from workers.job import JobSpec

    return JobSpec(**{"system": "cartpole", "samples": 5, "shard_size": 2, "seed": 0, "check_fraction": 0.0, **over})


def shard_entry(n_rows: int, ok: int, failed: int = 0) -> dict:
    """The manifest entry of a committed shard of ``n_rows`` rows, ``ok`` of them regular."""
    counts = {"ok": ok, "failed": failed, "infeasible": 0, "degenerate": n_rows - ok - failed}
    return {
        "n_rows": n_rows,
        "file": "f.parquet",
        "size_bytes": 10,
        "summary": {"status_counts": counts, "node_id": "n1"},
    }


STUDY_SPEC = {
    "system": "cartpole",
    "strategy": "turbo",
    "seed": 3,
    "failure_reward": -1.0,
    "lease_s": 600.0,
    "grace_s": 300.0,
    "settings": {"length_init": 0.4},
    "parameters": None,
    "model_id": None,
}
"""A TuRBO study of the cartpole, as the tuning engine's create_study takes it."""


def reward_of(theta: dict[str, float]) -> float:
    """A smooth stand-in for an episode: best at M = 0.9, C2 = 1.4."""
    return -((theta["M"] - 0.9) ** 2) / 0.1 - ((theta["C2"] - 1.4) ** 2) / 0.1
