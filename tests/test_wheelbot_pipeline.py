"""A tiny wheelbot synthesis job end to end: POST /jobs through the real app, scheduler and a
local Ray instance, into Parquet shards with the wheelbot's shapes and provenance."""

from __future__ import annotations

import io

import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.service import ServiceSettings, SynthesisService
from tests.helpers import wait_for, wait_training

JOB = {"system": "wheelbot", "samples": 2, "shard_size": 1, "seed": 7, "check_fraction": 0.0}


@pytest.fixture(scope="module")
def client(ray_cluster, tmp_path_factory):
    svc = SynthesisService(ServiceSettings(data_dir=tmp_path_factory.mktemp("wb"), max_in_flight=2))
    with TestClient(create_app(service=svc)) as c:
        yield c
    svc.close()


@pytest.fixture(scope="module")
def wheelbot_job(client):
    """The answer to POST /jobs of JOB and the job once it has finished: synthesised once, for
    both tests (a wheelbot sample takes seconds)."""
    res = client.post("/api/v1/jobs", json=JOB)
    return res, wait_for(client, res.json()["id"], {"succeeded", "failed"})


@pytest.mark.slow
def test_wheelbot_job_synthesises_a_dataset(client, wheelbot_job):
    res, job = wheelbot_job
    assert res.status_code == 201
    assert job["state"] == "succeeded" and job["progress"]["samples_done"] == 2
    ds = client.get(f"/api/v1/datasets/{job['id']}").json()
    meta = ds["metadata"]
    assert meta["system"] == "wheelbot" and meta["horizon"] == 60 and meta["dt"] == 0.02
    assert meta["parameter_names"][0] == "m_WR" and len(meta["theta_nominal"]) == 11
    assert meta["solver_options"]["integrator"] == "collocation"
    table = pq.read_table(io.BytesIO(client.get(ds["shards"][0]["download"]).content))
    assert table.schema.field("du_dtheta").type.shape == [60, 2, 11]
    assert table.schema.field("x_opt").type.shape == [61, 10]
    assert ds["status_counts"].get("ok", 0) == 2  # measured for seed 7: both samples regular


@pytest.mark.slow
def test_wheelbot_training_gets_the_papers_networks(client, wheelbot_job):
    _, job = wheelbot_job
    assert job["state"] == "succeeded"
    res = client.post("/api/v1/trainings", json={"dataset_id": job["id"], "validation_instances": 0})
    assert res.status_code == 201
    opts = res.json()["options"]
    assert opts["action_hidden"] == [100] * 4 and opts["sensitivity_hidden"] == [100] * 8
    assert opts["activation"] == "relu-tanh"
    # two samples are too few to train on: the run fails with the reason, stored
    row = wait_training(client, res.json()["id"], {"succeeded", "failed"})
    assert row["state"] == "failed" and "need at least 10" in row["error"]
