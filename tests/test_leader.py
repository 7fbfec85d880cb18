"""One leader per database: the lease on SQLite and PostgreSQL, and two `paampc serve` processes
on one PostgreSQL database whose leader is killed with -9 mid-job."""

from __future__ import annotations

import os
import signal
import time

import httpx
import pyarrow.compute as pc
import pytest

from services.dataset_store import Dataset
from services.job_store import JobStore
from services.leader import LeaderElection
from tests.helpers import free_port, fresh_postgres_database, serve, wait_for, wait_up


def _wait(condition, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.05)


def test_one_lease_holder_and_takeover(database_url):
    a_store, b_store = JobStore(database_url), JobStore(database_url)
    events: list[str] = []
    a = LeaderElection(
        a_store.engine, "synthesis", lambda: events.append("a up"), lambda: events.append("a down"), 0.05
    )
    b = LeaderElection(
        b_store.engine, "synthesis", lambda: events.append("b up"), lambda: events.append("b down"), 0.05
    )
    training = LeaderElection(b_store.engine, "training", lambda: events.append("t up"), lambda: None, 0.05)
    try:
        a.start()
        b.start()
        training.start()  # another role: its own lease, taken beside a's
        assert a.is_leader and not b.is_leader and training.is_leader
        time.sleep(0.3)
        assert not b.is_leader  # a standby keeps trying without taking it
        a.stop()  # the leader goes: the standby takes over within its poll
        _wait(lambda: b.is_leader)
        assert events == ["a up", "t up", "a down", "b up"]
        a_store.engine.dispose()  # ...and the lease is not left behind in a's connection pool
    finally:
        for lease in (a, b, training):
            lease.stop()
        a_store.engine.dispose()
        b_store.engine.dispose()


def _serve_up(data_dir, url: str, *extra: str):
    """A ``paampc serve`` that is up, and its base URL. A free port can be taken by another
    process (a Ray worker of the other service binds ephemeral ports too) before serve binds it:
    then serve exits saying so, and another port is tried."""
    for _ in range(3):
        port = free_port()
        proc = serve(data_dir, port, url, *extra)
        try:
            wait_up(f"http://127.0.0.1:{port}", proc)
            return proc, f"http://127.0.0.1:{port}"
        except AssertionError:
            logs = "".join(p.read_text() for p in data_dir.glob("serve-*.log"))
            if proc.poll() is None or "address already in use" not in logs:
                raise
            for log in data_dir.glob("serve-*.log"):
                log.unlink()
    raise AssertionError("no free port for serve in three tries")


@pytest.mark.slow
def test_two_services_one_leader_kill_9_and_the_follower_finishes_the_job(tmp_path):
    url = fresh_postgres_database(f"paampc_leader_{os.getpid()}")
    store = tmp_path / "datasets"  # one dataset store, as every node of a deployment mounts it
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    extra = ("--store", str(store), "--max-in-flight", "2")
    leader = follower = None
    try:
        leader, _ = _serve_up(tmp_path / "a", url, *extra)
        follower, follower_base = _serve_up(tmp_path / "b", url, *extra)
        body = {"system": "cartpole", "samples": 40, "shard_size": 2, "seed": 9, "check_fraction": 0.0}
        with httpx.Client(base_url=follower_base, timeout=30) as api:  # the follower takes writes too
            job_id = api.post("/api/v1/jobs", json=body).json()["id"]
            _wait(lambda: api.get(f"/api/v1/jobs/{job_id}").json()["progress"]["shards_done"] >= 3, 240)
            os.killpg(leader.pid, signal.SIGKILL)
            leader.wait()
            killed_at = time.time()
            job = wait_for(api, job_id, {"succeeded", "failed"}, timeout=300)
        assert job["state"] == "succeeded", job
        table = Dataset(store / job_id).read_table()
        assert sorted(table.column("sample_index").to_pylist()) == list(range(40))  # exactly its rows
        assert pc.count_distinct(table.column("sample_index")).as_py() == 40

        jobs = JobStore(url)
        shards = jobs.shards(job_id)
        jobs.engine.dispose()
        owners = {sh.owner.split(":")[1] for sh in shards}
        assert owners == {str(leader.pid), str(follower.pid)}  # the leader ran shards, then the follower
        for sh in shards:
            if sh.owner.split(":")[1] == str(follower.pid):
                # the follower dispatched nothing while the leader lived: no shard ran twice at once
                assert sh.started_at.timestamp() >= killed_at - 0.5
        first = min(sh.started_at.timestamp() for sh in shards if sh.owner.split(":")[1] == str(follower.pid))
        print(f"takeover: the follower's first shard started {first - killed_at:.2f} s after the kill")
        log = next((tmp_path / "b").glob("serve-*.log")).read_text()
        assert "synthesis lease taken" in log
    finally:
        for proc in (leader, follower):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(timeout=60)


@pytest.mark.slow
def test_a_shard_past_its_deadline_is_cancelled_and_retried(ray_cluster, tmp_path):
    from services.service import ServiceSettings, SynthesisService
    from workers.job import JobSpec

    settings = ServiceSettings(data_dir=tmp_path, max_in_flight=1, max_attempts=2, shard_timeout_s=0.5)
    svc = SynthesisService(settings)
    try:
        # a wheelbot sample takes seconds: every attempt runs past half a second
        job, _ = svc.jobs.create_job(JobSpec("wheelbot", 4, shard_size=4, check_fraction=0.0), str(svc.store_root))
        _wait(lambda: svc.jobs.get_job(job.id).state == "failed", 120)
        (shard,) = svc.jobs.shards(job.id)
        assert shard.attempts == 2 and shard.last_error == "deadline: still running after 0.5 s"
        assert "after 2 attempts: deadline" in svc.jobs.get_job(job.id).error
    finally:
        svc.close()
