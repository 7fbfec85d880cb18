"""A real two-node Ray cluster on loopback: `ray start --head` and a second `ray start --address`
node, PostgreSQL as the job store, `paampc serve --ray-address --database-url`. A job's shards
run on both nodes (the node id recorded per shard says where), and stopping the second node
mid-job loses nothing: the job ends with exactly its rows, each sample once."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import pyarrow.compute as pc
import pytest

from services.dataset_store import Dataset
from tests.helpers import ROOT, free_port, fresh_postgres_database, wait_up

RAY = str(Path(sys.executable).parent / "ray")
ENV = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}


def _start(args: list[str], log: Path) -> subprocess.Popen:
    out = open(log, "w")  # noqa: SIM115 - lives with the process
    return subprocess.Popen(args, cwd=ROOT, env=ENV, start_new_session=True, stdout=out, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to `ray start --block` stops its node; then make sure the whole group is gone."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(20)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)


def _alive_nodes(address: str) -> list[str]:
    code = (
        f"import json, ray; ray.init(address={address!r}, log_to_driver=False); "
        "print(json.dumps([n['NodeID'] for n in ray.nodes() if n['Alive']]))"
    )
    res = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def _wait_nodes(address: str, count: int, timeout: float = 90) -> list[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        nodes = _alive_nodes(address)
        if len(nodes) == count:
            return nodes
        time.sleep(1)
    raise AssertionError(f"the cluster did not reach {count} alive nodes: {nodes}")


@pytest.mark.slow
def test_shards_run_on_both_nodes_and_losing_one_loses_nothing(tmp_path):
    ray_tmp = Path(tempfile.mkdtemp(prefix="pr-", dir="/tmp"))  # Ray's socket paths must stay short
    port = free_port()
    address = f"127.0.0.1:{port}"
    node = ["--node-ip-address=127.0.0.1", "--num-cpus=1", "--block", "--disable-usage-stats"]
    head = _start(
        [RAY, "start", "--head", f"--port={port}", "--include-dashboard=false", f"--temp-dir={ray_tmp}", *node],
        tmp_path / "head.log",
    )
    procs = [head]
    try:
        (head_id,) = _wait_nodes(address, 1)
        worker = _start([RAY, "start", f"--address={address}", *node], tmp_path / "worker.log")
        procs.append(worker)
        (worker_id,) = set(_wait_nodes(address, 2)) - {head_id}

        url = fresh_postgres_database(f"paampc_multinode_{os.getpid()}")
        api_port = free_port()
        base = f"http://127.0.0.1:{api_port}/api/v1"
        serve = _start(
            [
                sys.executable, "-m", "api.cli", "serve",
                "--port", str(api_port),
                "--data-dir", str(tmp_path / "data"),
                "--store", str(tmp_path / "shared-store"),
                "--ray-address", address,
                "--database-url", url,
            ],
            tmp_path / "serve.log",
        )  # fmt: skip
        procs.append(serve)
        wait_up(base.removesuffix("/api/v1"), serve)
        body = {"system": "cartpole", "samples": 40, "shard_size": 2, "seed": 21, "check_fraction": 0.0}
        job_id = httpx.post(f"{base}/jobs", json=body).json()["id"]

        # let the second node finish some shards, then stop it while shards remain
        deadline = time.monotonic() + 300
        while True:
            job = httpx.get(f"{base}/jobs/{job_id}").json()
            shards = httpx.get(f"{base}/jobs/{job_id}/shards").json()["items"]
            on_worker = [s for s in shards if s["state"] == "succeeded" and s["node_id"] == worker_id]
            if len(on_worker) >= 2:
                break
            assert job["state"] in ("queued", "running"), job
            assert time.monotonic() < deadline, job
            time.sleep(0.2)
        assert job["progress"]["shards_done"] < job["progress"]["shards_total"] - 2, "the job ended too soon"
        _stop(worker)
        assert _wait_nodes(address, 1) == [head_id]

        while (job := httpx.get(f"{base}/jobs/{job_id}").json())["state"] in ("queued", "running"):
            assert time.monotonic() < deadline, job
            time.sleep(0.5)
        shards = httpx.get(f"{base}/jobs/{job_id}/shards").json()["items"]
        assert job["state"] == "succeeded", (job["error"], [s["last_error"] for s in shards])
        assert all(s["state"] == "succeeded" for s in shards)
        nodes = {s["node_id"] for s in shards}
        assert nodes == {head_id, worker_id}, nodes
        # shards after the loss ran on the head
        assert sum(s["node_id"] == head_id for s in shards) > len(on_worker)

        table = Dataset(tmp_path / "shared-store" / job_id).read_table()
        assert table.num_rows == 40
        assert sorted(pc.unique(table.column("sample_index")).to_pylist()) == list(range(40))
    finally:
        for proc in reversed(procs):
            _stop(proc)
