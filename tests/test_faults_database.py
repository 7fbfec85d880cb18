"""PostgreSQL restarted mid-job (issue 25): the service rides out the outage and reconnects, the
job ends with exactly its rows, and /health/ready is 503 while the database is down and 200 after.

The server restarted is a private PostgreSQL cluster of this test (initdb into a temporary
directory, on a port of its own), not the machine's shared one on 5432: a restart of that one
would cut every other test and service using it. It is started, stopped and started again with
pg_ctl, which is what ``pg_ctlcluster … restart`` runs. The test skips, saying why, where the
PostgreSQL server binaries are missing or cannot be run."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.dataset_store import Dataset
from services.service import ServiceSettings, SynthesisService
from tests.helpers import free_port, wait_for, wait_training


def _postgres_bindir() -> Path | None:
    candidates = []
    if shutil.which("pg_config"):
        res = subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True)
        candidates.append(Path(res.stdout.strip()))
    candidates += sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True)
    for bindir in candidates:
        if (bindir / "initdb").is_file() and (bindir / "pg_ctl").is_file():
            return bindir
    return None


class PrivateCluster:
    """A throwaway PostgreSQL cluster on 127.0.0.1:``port``, run as the postgres user when this
    process is root (the server refuses to run as root), else as this user."""

    def __init__(self, bindir: Path, port: int) -> None:
        self.bindir, self.port = bindir, port
        # not under pytest's tmp_path: its parents are private to this user, and the server may
        # run as another (postgres) that must reach its data directory
        self.root = Path(tempfile.mkdtemp(prefix="paampc-test-pg-"))
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.as_user: list[str] = []
        if os.geteuid() == 0:
            self.as_user = ["runuser", "-u", "postgres", "--"]
            shutil.chown(self.root, "postgres")
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{port}/postgres"

    def _run(self, tool: str, *args: str) -> None:
        res = subprocess.run([*self.as_user, str(self.bindir / tool), *args], capture_output=True, text=True)
        if res.returncode != 0:
            log = self.log.read_text() if self.log.exists() else ""
            raise RuntimeError(f"{tool} {' '.join(args)} failed: {res.stdout}{res.stderr}{log[-2000:]}")

    def init(self) -> None:
        self._run("initdb", "-D", str(self.data), "-U", "postgres", "-A", "trust", "--no-sync")

    def start(self) -> None:
        options = f"-p {self.port} -c listen_addresses=127.0.0.1 -k {self.root} -c fsync=off"
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-o", options, "-w", "-t", "60", "start")

    def stop(self, mode: str = "fast") -> None:
        self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop")

    def destroy(self) -> None:
        with contextlib.suppress(RuntimeError):
            self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture
def private_postgres() -> Iterator[PrivateCluster]:
    bindir = _postgres_bindir()
    if bindir is None:
        pytest.skip("no PostgreSQL server binaries (initdb, pg_ctl) to run a private cluster")
    if os.geteuid() == 0 and not shutil.which("runuser"):
        pytest.skip("running as root without runuser: cannot start PostgreSQL as another user")
    cluster = PrivateCluster(bindir, free_port())
    try:
        cluster.init()
        cluster.start()
    except (RuntimeError, OSError, LookupError) as exc:  # LookupError: no postgres user to chown to
        cluster.destroy()
        pytest.skip(f"cannot run a private PostgreSQL cluster here: {str(exc)[:300]}")
    yield cluster
    cluster.destroy()


def _until(predicate, what: str, timeout: float = 120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_postgres_restarted_mid_job(ray_cluster, private_postgres, tmp_path):
    samples, shard_size = 60, 2
    settings = ServiceSettings(
        data_dir=tmp_path, database_url=private_postgres.url, max_in_flight=1, lease_poll_s=0.2, run_training=False
    )
    service = SynthesisService(settings)
    try:
        with TestClient(create_app(service=service), base_url="http://127.0.0.1") as c:
            assert c.get("/api/v1/health/ready").status_code == 200
            parameters = [{"name": "M", "lower": 0.3, "upper": 0.7, "initial": 0.5}]
            study = {"system": "cartpole", "seed": 2, "parameters": parameters}
            created = c.post("/api/v1/studies", json=study)
            assert created.status_code == 201, created.text
            sid = created.json()["id"]
            body = {"system": "cartpole", "samples": samples, "shard_size": shard_size, "seed": 11}
            job = c.post("/api/v1/jobs", json={**body, "check_fraction": 0.0}).json()
            dataset = Dataset(service.store_root / job["id"])
            _until(lambda: len(dataset.manifest()) >= 2, "two committed shards")

            private_postgres.stop()  # mid-job: shards are committed, queued and running
            assert len(dataset.manifest()) < samples // shard_size
            down = c.get("/api/v1/health/ready")
            assert down.status_code == 503, down.text
            assert any("database unreachable" in r for r in down.json()["reasons"]), down.json()
            # a request that needs the database is a retryable 503 too, not a 500
            for during in (
                c.get(f"/api/v1/jobs/{job['id']}"),
                c.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "robot"}),
            ):
                assert during.status_code == 503 and during.headers["Retry-After"], during.text
            # long enough for the scheduler and the leases to meet the outage
            _until(lambda: not service.is_leader, "the synthesis leader to step down", timeout=30)
            assert c.get("/api/v1/health/ready").status_code == 503

            private_postgres.start()
            _until(lambda: c.get("/api/v1/health/ready").status_code == 200, "ready again after the restart")
            final = wait_for(c, job["id"], {"succeeded", "failed", "cancelled"})
            assert final["state"] == "succeeded", final
            assert final["progress"]["samples_done"] == samples and final["error"] is None

            # exactly its rows: every sample once, in the shards the manifest names
            entries = dataset.manifest()
            assert sorted(entries) == list(range(samples // shard_size))
            table = dataset.read_table()
            assert table.num_rows == samples
            assert sorted(table.column("sample_index").to_pylist()) == list(range(samples))
            for entry in entries.values():
                assert pq.read_metadata(dataset.shard_path(entry)).num_rows == entry.n_rows
            assert c.get(f"/api/v1/datasets/{job['id']}").json()["rows"] == samples
            shards = c.get(f"/api/v1/jobs/{job['id']}/shards").json()["items"]
            assert sum(sh["n_rows"] for sh in shards) == samples and {sh["state"] for sh in shards} == {"succeeded"}
            assert c.get("/api/v1/health/ready").status_code == 200
            # the tuning service is back as well: a robot's ask and tell pass
            trial = c.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "robot"})
            assert trial.status_code == 200, trial.text
            told = c.post(f"/api/v1/studies/{sid}/trials/{trial.json()['trial_id']}/tell", json={"reward": 0.5})
            assert told.status_code == 200, told.text
    finally:
        service.close()


def test_a_scheduler_back_from_an_outage_queues_only_its_shards_without_a_task(database_url):
    """What a scheduler claimed but could not dispatch or record while the database was away is
    queued again (JobStore.requeue_running(owner, keep)); its tasks in flight and the shards of
    other owners stay running."""
    from services.job_store import JobStore
    from tests.helpers import job_spec

    store = JobStore(database_url)
    try:
        job, _ = store.create_job(job_spec(samples=6, shard_size=2), "/nonexistent")
        mine = store.claim_shards(2, "me")
        theirs = store.claim_shards(1, "other")
        assert [sh.index for _, sh in mine] == [0, 1] and [sh.index for _, sh in theirs] == [2]
        assert store.requeue_running(owner="me", keep={(job.id, 0)}) == 1
        states = {sh.index: sh.state for sh in store.shards(job.id)}
        assert states == {0: "running", 1: "queued", 2: "running"}
        assert store.requeue_running(owner="me") == 1 and store.requeue_running() == 1
    finally:
        store.engine.dispose()


def test_sqlite_locked_past_its_busy_timeout_mid_job(ray_cluster, tmp_path):
    """SQLite's counterpart of a database that goes away: another process holds the write lock
    longer than the service's busy timeout (30 s). Every write of the scheduler fails meanwhile;
    a shard that commits its file in that time is recorded once the lock is gone (its outcome
    kept in flight, not dropped), and the job ends with exactly its rows."""
    import sqlite3

    samples, shard_size = 12, 2
    db = tmp_path / "paampc.db"
    settings = ServiceSettings(data_dir=tmp_path, database_url=f"sqlite:///{db}", max_in_flight=1, run_training=False)
    service = SynthesisService(settings)
    try:
        with TestClient(create_app(service=service), base_url="http://127.0.0.1") as c:
            body = {"system": "cartpole", "samples": samples, "shard_size": shard_size, "seed": 13}
            job = c.post("/api/v1/jobs", json={**body, "check_fraction": 0.0}).json()
            dataset = Dataset(service.store_root / job["id"])
            _until(lambda: len(dataset.manifest()) >= 1, "a committed shard")
            lock = sqlite3.connect(db, timeout=30, isolation_level=None)
            try:
                # locked while a shard is in flight: locked between a commit and the next claim,
                # the scheduler would have nothing running to commit meanwhile
                deadline = time.monotonic() + 120
                while True:
                    lock.execute("BEGIN EXCLUSIVE")
                    committed = len(dataset.manifest())
                    if any(index not in dataset.manifest() for _, index in service.scheduler.in_flight):
                        break
                    lock.execute("COMMIT")
                    assert time.monotonic() < deadline, "no shard in flight to lock the database under"
                    time.sleep(0.05)
                # the shard in flight commits its file meanwhile, and its record waits
                _until(lambda: len(dataset.manifest()) > committed, "a shard committed during the lock")
                time.sleep(35)  # past the busy timeout: the scheduler's writes fail
                recorded = c.get(f"/api/v1/jobs/{job['id']}").json()["progress"]["shards_done"]
                assert recorded < len(dataset.manifest())
            finally:
                if lock.in_transaction:
                    lock.execute("COMMIT")
                lock.close()
            final = wait_for(c, job["id"], {"succeeded", "failed", "cancelled"})
            assert final["state"] == "succeeded", final
            table = dataset.read_table()
            assert sorted(table.column("sample_index").to_pylist()) == list(range(samples))
            assert final["progress"]["samples_done"] == samples
    finally:
        service.close()


def test_a_training_that_ends_while_sqlite_is_locked_is_recorded_after(ray_cluster, tmp_path):
    """The training runner's side of the same outage: a training whose model is saved while the
    database refuses writes is recorded once it takes them again (its outcome used to be dropped,
    the training left running with no task)."""
    import sqlite3

    from workers.model_card import CARD_FILE

    db = tmp_path / "paampc.db"
    settings = ServiceSettings(data_dir=tmp_path, database_url=f"sqlite:///{db}", max_in_flight=2)
    service = SynthesisService(settings)
    try:
        with TestClient(create_app(service=service), base_url="http://127.0.0.1") as c:
            body = {"system": "cartpole", "samples": 24, "shard_size": 12, "seed": 8, "check_fraction": 0.0}
            dataset_id = wait_for(c, c.post("/api/v1/jobs", json=body).json()["id"], {"succeeded"})["id"]
            options = {"action_hidden": [8, 8], "sensitivity_hidden": [8, 8], "epochs": 3, "validation_instances": 0}

            def started(tid: str) -> bool:
                return c.get(f"/api/v1/trainings/{tid}").json()["state"] != "queued"

            lock = sqlite3.connect(db, timeout=30, isolation_level=None)
            for seed in range(5):
                tid = c.post("/api/v1/trainings", json={"dataset_id": dataset_id, "seed": seed, **options}).json()["id"]
                _until(partial(started, tid), "the training to run")
                lock.execute("BEGIN EXCLUSIVE")
                # under the lock nothing is recorded; a training that ended before it is no test: again
                (state,) = lock.execute("SELECT state FROM trainings WHERE id = ?", (tid,)).fetchone()
                if state == "running":
                    break
                lock.execute("COMMIT")
            else:
                pytest.fail("every training ended before the database could be locked")
            try:
                _until(lambda: (service.models_root / tid / CARD_FILE).exists(), "the model saved")
                time.sleep(35)  # past the busy timeout: recording it fails meanwhile
                assert c.get(f"/api/v1/trainings/{tid}").json()["state"] == "running"
            finally:
                lock.execute("COMMIT")
                lock.close()
            row = wait_training(c, tid, {"succeeded", "failed", "cancelled"}, timeout=120)
            assert row["state"] == "succeeded" and row["model_id"] == tid, row
            assert c.get(f"/api/v1/models/{tid}").status_code == 200
    finally:
        service.close()
