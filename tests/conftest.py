"""Shared fixtures: one local Ray instance per test session, one cartpole OCP per module."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("RAY_DEDUP_LOGS", "0")

ROOT = Path(__file__).resolve().parents[1]
PLUGINS = ROOT / "tests" / "plugins"
# The test-only system (tests/plugins/paampc_pointmass) is registered through the entry points of
# its own distribution, as an installed outside package would be. The path reaches this process
# now and, through PYTHONPATH, every subprocess and Ray worker the tests start.
sys.path.insert(0, str(PLUGINS))
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(PLUGINS), str(ROOT), os.environ.get("PYTHONPATH")]))


@pytest.fixture(scope="session")
def ray_cluster():
    """A real local Ray instance with 2 CPUs, started once for the whole test run."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def cartpole():
    from workers.systems import get_system

    return get_system("cartpole")


@pytest.fixture(scope="module")
def cartpole_ocp(cartpole):
    from workers.ocp import ParametricOcp

    return ParametricOcp(cartpole)


POSTGRES_ADMIN_URL = os.environ.get("PAAMPC_TEST_POSTGRES", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")


def _fresh_postgres_database(name: str) -> str:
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


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path):
    """One URL per backend; every test that takes it runs against both."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'paampc.db'}"
    return _fresh_postgres_database(f"paampc_test_{os.getpid()}")
