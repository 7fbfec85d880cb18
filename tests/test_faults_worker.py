"""A Ray worker killed with SIGKILL mid-shard (issue 25), on both backends: the shard is retried and
the dataset holds every sample exactly once. (tests/test_api_jobs.py's
test_killed_worker_makes_the_shard_retry covers the retry on SQLite; this one adds PostgreSQL,
the rows one by one and the files the manifest names.)"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pyarrow.parquet as pq
from fastapi.testclient import TestClient

from api.app import create_app
from services.dataset_store import Dataset
from services.service import ServiceSettings, SynthesisService
from tests.helpers import wait_for


def _parent(pid: int) -> int:
    return int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[1])


def _descends_from_me(pid: int) -> bool:
    me = os.getpid()
    while pid > 1:
        if pid == me:
            return True
        try:
            pid = _parent(pid)
        except (OSError, IndexError, ValueError):
            return False
    return False


def _shard_worker(timeout: float = 120.0) -> int:
    """The pid of a worker of this session's Ray running a shard task (none of another's)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for proc in Path("/proc").iterdir():
            if not proc.name.isdigit():
                continue
            try:
                cmd = (proc / "cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if cmd.startswith("ray::synthesize_shard") and _descends_from_me(int(proc.name)):
                return int(proc.name)
        time.sleep(0.02)
    raise AssertionError("no shard worker process to kill")


def test_a_worker_killed_mid_shard_makes_it_retry_without_duplicate_rows(ray_cluster, database_url, tmp_path):
    samples, shard_size = 40, 20
    settings = ServiceSettings(data_dir=tmp_path, database_url=database_url, max_in_flight=1, run_training=False)
    service = SynthesisService(settings)
    try:
        with TestClient(create_app(service=service), base_url="http://127.0.0.1") as c:
            body = {"system": "cartpole", "samples": samples, "shard_size": shard_size, "seed": 21}
            job_id = c.post("/api/v1/jobs", json={**body, "check_fraction": 0.0}).json()["id"]
            dataset = Dataset(service.store_root / job_id)
            victim = _shard_worker()
            time.sleep(0.1)  # into its solves (a shard of 20 takes far longer than this)
            os.kill(victim, signal.SIGKILL)

            final = wait_for(c, job_id, {"succeeded", "failed", "cancelled"})
            assert final["state"] == "succeeded", final
            shards = c.get(f"/api/v1/jobs/{job_id}/shards").json()["items"]
            retried = [sh for sh in shards if sh["attempts"] >= 2]
            assert retried and "worker lost" in retried[0]["last_error"], shards
            entries = dataset.manifest()
            assert sorted(entries) == [0, 1]
            assert {p.name for p in dataset.shard_dir.iterdir()} == {e.file for e in entries.values()}
            for entry in entries.values():
                assert pq.read_metadata(dataset.shard_path(entry)).num_rows == entry.n_rows == shard_size
            indices = dataset.read_table().column("sample_index").to_pylist()
            assert sorted(indices) == list(range(samples))  # every sample once
            assert c.get(f"/api/v1/datasets/{job_id}").json()["rows"] == samples
    finally:
        service.close()
