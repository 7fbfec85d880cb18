"""`paampc serve` killed with SIGKILL mid-job and started again: the job resumes and ends with
exactly the requested rows, no duplicate sample, and no committed shard recomputed."""

from __future__ import annotations

import os
import signal
import time

import httpx
import pyarrow.compute as pc
import pytest

from services.dataset_store import Dataset
from tests.helpers import free_port, fresh_postgres_database, serve, wait_up


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_kill_9_and_restart_resumes_the_job(tmp_path, backend):
    url = (
        f"sqlite:///{tmp_path / 'jobs.db'}"
        if backend == "sqlite"
        else fresh_postgres_database(f"paampc_restart_{os.getpid()}")
    )
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(tmp_path, port, url)
    try:
        wait_up(base, proc)
        body = {"system": "cartpole", "samples": 20, "shard_size": 2, "seed": 2, "check_fraction": 0.0}
        job_id = httpx.post(f"{base}/api/v1/jobs", json=body).json()["id"]
        deadline = time.monotonic() + 180
        while httpx.get(f"{base}/api/v1/jobs/{job_id}").json()["progress"]["shards_done"] < 2:
            assert time.monotonic() < deadline
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    dataset_dir = tmp_path / "datasets" / job_id
    before = {i: e.file for i, e in Dataset(dataset_dir).manifest().items()}
    assert 2 <= len(before) < 10

    proc = serve(tmp_path, port, url)
    try:
        wait_up(base, proc)
        deadline = time.monotonic() + 300
        while (job := httpx.get(f"{base}/api/v1/jobs/{job_id}").json())["state"] not in ("succeeded", "failed"):
            assert time.monotonic() < deadline
            time.sleep(0.2)
        assert job["state"] == "succeeded" and job["progress"]["samples_done"] == 20
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
    entries = Dataset(dataset_dir).manifest()
    for index, file in before.items():
        assert entries[index].file == file, "committed shards are not recomputed"
    table = Dataset(dataset_dir).read_table()
    assert table.num_rows == 20 and pc.count_distinct(table.column("sample_index")).as_py() == 20


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_requeues_running_shards(tmp_path):
    from services.job_store import JobStore

    url = f"sqlite:///{tmp_path / 'jobs.db'}"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(tmp_path, port, url)
    try:
        wait_up(base, proc)
        body = {"system": "cartpole", "samples": 40, "shard_size": 4, "seed": 6, "check_fraction": 0.0}
        job_id = httpx.post(f"{base}/api/v1/jobs", json=body).json()["id"]
        deadline = time.monotonic() + 180
        while True:
            progress = httpx.get(f"{base}/api/v1/jobs/{job_id}").json()["progress"]
            if progress["shards_done"] >= 1 and progress["shards_running"] >= 1:
                break
            assert time.monotonic() < deadline
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    store = JobStore(url)
    states = [sh.state for sh in store.shards(job_id)]
    assert "running" not in states and "failed" not in states
    assert states.count("queued") >= 1 and store.get_job(job_id).state == "running"
    store.engine.dispose()
