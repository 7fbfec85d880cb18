"""Shared fixtures: one local Ray instance and one `paampc serve` on PostgreSQL per test session, one
cartpole OCP per module, a database URL per backend."""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Iterator

import pytest

from tests.helpers import ROOT, free_port, fresh_postgres_database, serve, wait_up

os.environ.setdefault("RAY_DEDUP_LOGS", "0")

PLUGINS = ROOT / "tests" / "plugins"
# The test-only system (tests/plugins/paampc_pointmass) is registered through the entry points of
# its own distribution, as an installed outside package would be. The path reaches this process
# now and, through PYTHONPATH, every subprocess and Ray worker the tests start.
sys.path.insert(0, str(PLUGINS))
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(PLUGINS), str(ROOT), os.environ.get("PYTHONPATH")]))


@pytest.fixture(scope="session", autouse=True)
def compiled_solvers():
    """The shipped systems' solvers compiled (OcpSettings.compiled) before any test runs, side by
    side: a test's first solve otherwise waits minutes for a compilation (once per machine)."""
    import subprocess

    builds = ("cached_ocp('cartpole').solver", "cached_ocp('wheelbot').fatrop_solver", "cached_ocp('wheelbot').solver")
    procs = [
        subprocess.Popen([sys.executable, "-c", f"from workers.shard import cached_ocp; {build}"], cwd=ROOT)
        for build in builds
    ]
    assert all(p.wait() == 0 for p in procs), "building the compiled solvers failed"


@pytest.fixture(scope="session")
def ray_cluster():
    """A real local Ray instance with 2 CPUs, started once for the whole test run."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def ray_address(ray_cluster) -> str:
    """The address of that Ray instance, for a `paampc serve` or `paampc training-service`
    subprocess to join with --ray-address, as a deployment's services join their cluster, instead
    of starting a Ray instance of its own (seconds of CPU on each start). Tests that kill a service
    mid-job keep their own: there the service's Ray goes down with it."""
    return ray_cluster.get_runtime_context().gcs_address


@pytest.fixture(scope="module")
def cartpole():
    from workers.systems import get_system

    return get_system("cartpole")


@pytest.fixture(scope="module")
def cartpole_ocp(cartpole):
    from workers.ocp import ParametricOcp

    return ParametricOcp(cartpole)


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path):
    """One URL per backend; every test that takes it runs against both."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'paampc.db'}"
    return fresh_postgres_database(f"paampc_test_{os.getpid()}")


@pytest.fixture
def client(tmp_path, database_url):
    """A scheduler-less service over each backend, through the app in process (a module's own
    ``client`` fixture takes its place there)."""
    from fastapi.testclient import TestClient

    from api.app import create_app
    from services.service import ServiceSettings, SynthesisService

    service = SynthesisService(ServiceSettings(data_dir=tmp_path, database_url=database_url), start_scheduler=False)
    with TestClient(create_app(service=service), base_url="http://127.0.0.1") as c:
        yield c
    service.close()


@pytest.fixture(scope="session")
def served(tmp_path_factory, ray_address) -> Iterator[str]:
    """The base URL of one `paampc serve` on PostgreSQL (no training runner, one shard at a time,
    on the session's Ray instance), started once for the run: the tests that take it
    (tests/test_client.py, tests/test_batch_ask.py) each work on studies of their own."""
    data_dir = tmp_path_factory.mktemp("client-serve")
    url = fresh_postgres_database(f"paampc_client_{os.getpid()}")
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(data_dir, port, url, "--no-training", "--max-in-flight", "1", "--ray-address", ray_address)
    try:
        wait_up(base, proc)
        yield base
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
