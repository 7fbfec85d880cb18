"""The REST API against the real app, a real scheduler and a real local Ray instance."""

from __future__ import annotations

import io
import os
import signal
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.service import ServiceSettings, SynthesisService
from tests.helpers import wait_for

SMALL = {"system": "cartpole", "samples": 4, "shard_size": 2, "seed": 1, "check_fraction": 0.0}


@pytest.fixture(scope="module")
def service(ray_cluster, tmp_path_factory):
    svc = SynthesisService(ServiceSettings(data_dir=tmp_path_factory.mktemp("svc"), max_in_flight=2))
    yield svc
    svc.close()


@pytest.fixture(scope="module")
def client(service):
    with TestClient(create_app(service=service)) as c:
        yield c


def test_job_runs_to_succeeded_and_its_dataset_is_served(client):
    res = client.post("/api/v1/jobs", json=SMALL)
    assert res.status_code == 201 and res.headers["Location"].endswith(res.json()["id"])
    job = wait_for(client, res.json()["id"], {"succeeded", "failed"})
    assert job["state"] == "succeeded"
    assert job["progress"]["samples_done"] == 4 and job["progress"]["shards_done"] == 2
    shards = client.get(f"/api/v1/jobs/{job['id']}/shards").json()["items"]
    assert len(shards) == 2 and all(sh["attempts"] == 1 and sh["node_id"] for sh in shards)
    ds = client.get(f"/api/v1/datasets/{job['id']}").json()
    assert ds["rows"] == 4 and sum(ds["status_counts"].values()) == 4
    assert {f["name"] for f in ds["arrow_schema"]} >= {"x0", "u_opt", "du_dtheta", "status"}
    assert ds["metadata"]["parameter_names"] == ["m_add", "M", "C1", "C2", "C3"]
    raw = client.get(ds["shards"][1]["download"])
    assert raw.status_code == 200
    table = pq.read_table(io.BytesIO(raw.content))
    assert table.column("sample_index").to_pylist() == [2, 3]
    listed = client.get("/api/v1/jobs", params={"state": "succeeded"}).json()
    assert job["id"] in [j["id"] for j in listed["items"]]


def test_idempotent_submission(client):
    headers = {"Idempotency-Key": "same-key"}
    first = client.post("/api/v1/jobs", json={**SMALL, "seed": 7}, headers=headers)
    again = client.post("/api/v1/jobs", json={**SMALL, "seed": 7}, headers=headers)
    assert first.status_code == 201 and again.status_code == 200 and again.json()["id"] == first.json()["id"]
    other = client.post("/api/v1/jobs", json={**SMALL, "seed": 8}, headers=headers)
    assert other.status_code == 409 and "different body" in other.json()["detail"]
    wait_for(client, first.json()["id"], {"succeeded"})


@pytest.mark.parametrize(
    ("body", "field", "reason"),
    [
        ({**SMALL, "system": "segway"}, "system", "unknown system"),
        ({**SMALL, "samples": 0}, "samples", "greater than 0"),
        ({**SMALL, "shard_size": -1}, "shard_size", "greater than 0"),
        ({**SMALL, "region": {"lower": [1, 0, 0, 0], "upper": [0, 1, 1, 1]}}, "region", "must be below"),
        ({**SMALL, "region": {"lower": [0, 0], "upper": [1, 1]}}, "", "region needs 4 values"),
        ({**SMALL, "options": {"warp_drive": 1}}, "options.warp_drive", "Extra inputs"),
        ({**SMALL, "options": {"max_iter": 1}}, "options.max_iter", "greater than or equal"),
        ({**SMALL, "options": {"bound_residual": True}}, "options.bound_residual", "lqr_residual"),
        ({**SMALL, "check_fraction": 2}, "check_fraction", "less than or equal"),
        ({**SMALL, "colour": "red"}, "colour", "Extra inputs"),
    ],
)
def test_invalid_jobs_get_422_with_field_and_reason(client, body, field, reason):
    before = client.get("/api/v1/jobs").json()["total"]
    res = client.post("/api/v1/jobs", json=body)
    assert res.status_code == 422
    errors = res.json()["errors"]
    assert any(e["field"] == field and reason in e["reason"] for e in errors), errors
    assert client.get("/api/v1/jobs").json()["total"] == before


def test_unknown_ids_are_404_and_bad_queries_422(client):
    assert client.get("/api/v1/jobs/nope").status_code == 404
    assert client.post("/api/v1/jobs/nope/cancel").status_code == 404
    assert client.get("/api/v1/datasets/nope").status_code == 404
    job = client.post("/api/v1/jobs", json={**SMALL, "seed": 9}).json()
    wait_for(client, job["id"], {"succeeded"})
    assert client.get(f"/api/v1/datasets/{job['id']}/shards/99").status_code == 404
    assert client.get("/api/v1/jobs", params={"state": "exploded"}).status_code == 422
    assert client.get("/api/v1/jobs", params={"limit": 0}).status_code == 422
    assert client.post(f"/api/v1/jobs/{job['id']}/cancel").status_code == 409


def test_cancel_stops_a_running_job_and_keeps_committed_shards(client):
    job = client.post("/api/v1/jobs", json={**SMALL, "samples": 40, "shard_size": 4, "seed": 3}).json()
    deadline = time.monotonic() + 120
    while client.get(f"/api/v1/jobs/{job['id']}").json()["progress"]["shards_done"] < 1:
        assert time.monotonic() < deadline
        time.sleep(0.2)
    res = client.post(f"/api/v1/jobs/{job['id']}/cancel")
    assert res.status_code == 200 and res.json()["cancel_requested"]
    final = wait_for(client, job["id"], {"cancelled", "succeeded", "failed"})
    assert final["state"] == "cancelled"
    done = final["progress"]["shards_done"]
    assert 1 <= done < 10
    ds = client.get(f"/api/v1/datasets/{job['id']}").json()
    assert ds["rows"] == 4 * done and len(ds["shards"]) == done


def _descends_from(pid: int, ancestor: int) -> bool:
    while pid > 1:
        if pid == ancestor:
            return True
        try:
            pid = int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            return False
    return False


def _shard_worker_pids() -> list[int]:
    """Shard-task worker processes of this test session's Ray instance (not of any other)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmd = (proc / "cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if cmd.startswith("ray::synthesize_shard") and _descends_from(int(proc.name), os.getpid()):
                pids.append(int(proc.name))
    return pids


def _kill_a_shard_worker(timeout: float = 120.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pids = _shard_worker_pids()
        if pids:
            os.kill(pids[0], signal.SIGKILL)
            return pids[0]
        time.sleep(0.05)
    raise AssertionError("no shard worker process to kill")


def test_killed_worker_makes_the_shard_retry(client):
    job = client.post("/api/v1/jobs", json={**SMALL, "samples": 12, "shard_size": 6, "seed": 4}).json()
    _kill_a_shard_worker()
    final = wait_for(client, job["id"], {"succeeded", "failed"})
    assert final["state"] == "succeeded"
    shards = client.get(f"/api/v1/jobs/{job['id']}/shards").json()["items"]
    retried = [sh for sh in shards if sh["attempts"] >= 2]
    assert retried and "worker lost" in retried[0]["last_error"]
    ds = client.get(f"/api/v1/datasets/{job['id']}").json()
    assert ds["rows"] == 12


def test_shard_out_of_attempts_fails_its_job(ray_cluster, tmp_path):
    svc = SynthesisService(ServiceSettings(data_dir=tmp_path, max_in_flight=1, max_attempts=1))
    try:
        with TestClient(create_app(service=svc)) as c:
            job = c.post("/api/v1/jobs", json={**SMALL, "samples": 12, "shard_size": 6, "seed": 5}).json()
            _kill_a_shard_worker()
            final = wait_for(c, job["id"], {"succeeded", "failed", "cancelled"})
            assert final["state"] == "failed"
            assert "failed after 1 attempts: worker lost" in final["error"]
    finally:
        svc.close()
