"""Trainings and models over the REST API, with the real scheduler and Ray."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.service import ServiceSettings, SynthesisService
from tests.helpers import wait_for, wait_training
from workers.model_card import card_from_json
from workers.policy import AmpcPolicy

TINY = {
    "action_hidden": [16, 16],
    "sensitivity_hidden": [16, 16],
    "epochs": 20,
    "batch_size": 32,
    "validation_instances": 1,
    "validation_states": 1,
}


@pytest.fixture(scope="module")
def client(ray_cluster, tmp_path_factory):
    settings = ServiceSettings(data_dir=tmp_path_factory.mktemp("trainsvc"), max_in_flight=2, max_trainings=2)
    svc = SynthesisService(settings)
    with TestClient(create_app(service=svc)) as c:
        yield c
    svc.close()


@pytest.fixture(scope="module")
def dataset_id(client):
    body = {"system": "cartpole", "samples": 24, "shard_size": 12, "seed": 8, "check_fraction": 0.0}
    job = client.post("/api/v1/jobs", json=body).json()
    return wait_for(client, job["id"], {"succeeded"})["id"]


def test_training_produces_a_model_with_artifacts(client, dataset_id):
    res = client.post("/api/v1/trainings", json={"dataset_id": dataset_id, **TINY, "sensitivity_smoothness": 0.5})
    assert res.status_code == 201
    row = wait_training(client, res.json()["id"], {"succeeded", "failed"})
    assert row["state"] == "succeeded", row["error"]
    assert row["progress"]["network"] == "sensitivity" and row["progress"]["epoch"] >= 0
    # unset network fields are stored as the system's defaults: the row says what was trained
    assert row["options"]["activation"] == "tanh" and row["options"]["action_lr"] == 3e-3
    assert row["options"]["action_hidden"] == [16, 16]
    model = client.get(f"/api/v1/models/{row['model_id']}").json()
    assert model["parameter_names"] == ["m_add", "M", "C1", "C2", "C3"]
    assert model["metrics"]["n_train"] + model["metrics"]["n_val"] > 10
    assert "instances_theta_true" in model["validation"]
    assert model["provenance"]["seed"] == 0
    desc = client.get(model["artifacts"]["json"]).json()
    assert AmpcPolicy(card_from_json(desc))([0.0, 3.1, 0.0, 0.0]).shape == (1,)
    assert desc["settings"]["sensitivity_smoothness"] == 0.5  # the option reaches the training
    assert b"paampc_policy" in client.get(model["artifacts"]["c-source"]).content
    unknown = client.get(f"/api/v1/models/{row['model_id']}/artifacts/tflite")  # formats are an enum
    assert unknown.status_code == 422 and unknown.json()["errors"][0]["field"] == "path.fmt"
    assert row["model_id"] in [m["id"] for m in client.get("/api/v1/models").json()["items"]]


def test_bad_training_requests(client, dataset_id):
    assert client.post("/api/v1/trainings", json={"dataset_id": "nope"}).status_code == 404
    for bad, field in [
        ({"action_hidden": [0]}, "action_hidden.0"),
        ({"activation": "sigmoid"}, "activation"),
        ({"epochs": 0}, "epochs"),
        ({"sensitivity_smoothness": -1.0}, "sensitivity_smoothness"),
        ({"colour": 1}, "colour"),
    ]:
        res = client.post("/api/v1/trainings", json={"dataset_id": dataset_id, **bad})
        assert res.status_code == 422 and any(e["field"] == field for e in res.json()["errors"]), res.json()
    job = client.post("/api/v1/jobs", json={"system": "cartpole", "samples": 30, "shard_size": 30}).json()
    res = client.post("/api/v1/trainings", json={"dataset_id": job["id"]})
    assert res.status_code == 409 and "no finished shard" in res.json()["detail"]
    client.post(f"/api/v1/jobs/{job['id']}/cancel")
    assert client.get("/api/v1/trainings/nope").status_code == 404
    assert client.get("/api/v1/models/nope").status_code == 404


def test_idempotent_training_and_cancel(client, dataset_id):
    body = {"dataset_id": dataset_id, **TINY, "epochs": 100000, "patience": 10000}
    first = client.post("/api/v1/trainings", json=body, headers={"Idempotency-Key": "t1"})
    again = client.post("/api/v1/trainings", json=body, headers={"Idempotency-Key": "t1"})
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    other = client.post("/api/v1/trainings", json={**body, "seed": 1}, headers={"Idempotency-Key": "t1"})
    assert other.status_code == 409
    tid = first.json()["id"]
    wait_training(client, tid, {"running"})
    assert client.post(f"/api/v1/trainings/{tid}/cancel").status_code == 200
    assert wait_training(client, tid, {"cancelled", "failed", "succeeded"})["state"] == "cancelled"
    assert client.post(f"/api/v1/trainings/{tid}/cancel").status_code == 409


def test_follow_mode_retrains_as_shards_commit(client):
    body = {"system": "cartpole", "samples": 48, "shard_size": 8, "seed": 12, "check_fraction": 0.0}
    job = client.post("/api/v1/jobs", json=body).json()
    deadline = time.monotonic() + 120
    while client.get(f"/api/v1/jobs/{job['id']}").json()["progress"]["shards_done"] < 2:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    res = client.post(
        "/api/v1/trainings",
        json={"dataset_id": job["id"], **TINY, "follow": True, "validation_instances": 0, "validation_states": 0},
    )
    assert res.status_code == 201
    row = wait_training(client, res.json()["id"], {"succeeded", "failed", "cancelled"})
    assert row["state"] == "succeeded", row["error"]
    assert wait_for(client, job["id"], {"succeeded"})["progress"]["shards_done"] == 6
    assert row["shards_used"] == 6 and row["rounds"] >= 2
    versions = [m for m in client.get("/api/v1/models").json()["items"] if m["training_id"] == row["id"]]
    assert len(versions) == row["rounds"] and row["model_id"] in {m["id"] for m in versions}
    first = client.get(f"/api/v1/models/{row['id']}").json()
    assert first["metrics"]["n_train"] < client.get(f"/api/v1/models/{row['model_id']}").json()["metrics"]["n_train"]


def test_trainings_run_side_by_side_up_to_max_trainings(client, dataset_id):
    """max_trainings 2: two queued trainings (a campaign's two seeds) run at once; a third waits."""
    body = {"dataset_id": dataset_id, **TINY, "epochs": 100000, "patience": 10000}
    ids = [client.post("/api/v1/trainings", json={**body, "seed": 10 + k}).json()["id"] for k in range(3)]
    for tid in ids[:2]:
        wait_training(client, tid, {"running"})
    assert client.get(f"/api/v1/trainings/{ids[2]}").json()["state"] == "queued"
    client.post(f"/api/v1/trainings/{ids[0]}/cancel")
    wait_training(client, ids[2], {"running"})  # a slot freed: the third starts
    for tid in ids:
        client.post(f"/api/v1/trainings/{tid}/cancel")
        assert wait_training(client, tid, {"cancelled", "failed", "succeeded"})["state"] == "cancelled"


def test_training_survives_a_service_restart(ray_cluster, tmp_path):
    settings = ServiceSettings(data_dir=tmp_path, max_in_flight=2)
    first = SynthesisService(settings)
    with TestClient(create_app(service=first)) as c:
        job = c.post(
            "/api/v1/jobs", json={"system": "cartpole", "samples": 16, "shard_size": 8, "check_fraction": 0.0}
        ).json()
        wait_for(c, job["id"], {"succeeded"})
        tid = c.post(
            "/api/v1/trainings", json={"dataset_id": job["id"], **TINY, "epochs": 3000, "patience": 3000}
        ).json()["id"]
        wait_training(c, tid, {"running"})
    first.close()  # the service stops mid-training: the training is queued again
    second = SynthesisService(settings)
    try:
        with TestClient(create_app(service=second)) as c:
            assert c.get(f"/api/v1/trainings/{tid}").json()["state"] in ("queued", "running")
            row = wait_training(c, tid, {"succeeded", "failed", "cancelled"}, timeout=600)
            assert row["state"] == "succeeded" and row["attempts"] == 2
            assert c.get(f"/api/v1/models/{row['model_id']}").status_code == 200
    finally:
        second.close()


def test_policy_sampling_job_is_driven_by_a_trained_model(client, dataset_id):
    """DAgger through the API: a job whose runs a model of this service drives."""
    row = client.post("/api/v1/trainings", json={"dataset_id": dataset_id, **TINY, "validation_instances": 0}).json()
    model_id = wait_training(client, row["id"], {"succeeded"})["model_id"]
    base = {"system": "cartpole", "samples": 6, "shard_size": 6, "seed": 2, "check_fraction": 0.0}
    for bad, status, field in [
        ({"sampling": "policy"}, 422, "policy_model_id"),
        ({"sampling": "closed_loop", "policy_model_id": model_id}, 422, "policy_model_id"),
        ({"sampling": "policy", "policy_model_id": "nope"}, 404, None),
        ({"sampling": "policy", "policy_model_id": model_id, "system": "wheelbot"}, 422, "policy_model_id"),
        ({"sampling": "policy", "policy_model_id": model_id, "rollout_steps": 0}, 422, "rollout_steps"),
    ]:
        res = client.post("/api/v1/jobs", json={**base, **bad})
        assert res.status_code == status, (bad, res.text)
        if field:
            assert field in res.text
    body = {**base, "sampling": "policy", "policy_model_id": model_id, "rollout_steps": 3}
    job = client.post("/api/v1/jobs", json=body).json()
    model = client.get(f"/api/v1/models/{model_id}").json()
    assert job["rollout_steps"] == 3 and job["policy_model"]
    done = wait_for(client, job["id"], {"succeeded", "failed"})
    assert done["state"] == "succeeded", done["error"]
    meta = client.get(f"/api/v1/datasets/{job['id']}").json()["metadata"]
    assert meta["sampling"]["mode"] == "policy" and meta["sampling"]["rollout_steps"] == 3
    assert meta["sampling"]["policy_model"] == job["policy_model"] and model["id"] == model_id


def test_a_training_on_several_datasets_reads_them_all(client, dataset_id):
    body = {"system": "cartpole", "samples": 12, "shard_size": 12, "seed": 9, "check_fraction": 0.0}
    other = wait_for(client, client.post("/api/v1/jobs", json=body).json()["id"], {"succeeded"})["id"]
    request = {"dataset_id": dataset_id, "also_dataset_ids": [other], **TINY, "validation_instances": 0}
    row = wait_training(client, client.post("/api/v1/trainings", json=request).json()["id"], {"succeeded", "failed"})
    assert row["state"] == "succeeded", row["error"]
    assert row["shards_used"] == 3 and row["options"]["also_dataset_ids"] == [other]  # 2 shards + 1
    provenance = client.get(f"/api/v1/models/{row['model_id']}").json()["provenance"]
    assert len(provenance["datasets"]) == 2 and provenance["dataset_rows"] == 36
    missing = client.post("/api/v1/trainings", json={**request, "also_dataset_ids": ["nope"]})
    assert missing.status_code == 404


def test_a_training_starts_from_a_model_of_the_same_system(client, dataset_id):
    """init_model_id: the training starts from that model's networks (its provenance names it); an
    unknown model is 404, a model of another system (the shipped wheelbot's) 422 on the field."""
    request = {"dataset_id": dataset_id, **TINY, "validation_instances": 0}
    first = wait_training(client, client.post("/api/v1/trainings", json=request).json()["id"], {"succeeded", "failed"})
    assert first["state"] == "succeeded", first["error"]
    res = client.post("/api/v1/trainings", json={**request, "epochs": 2, "init_model_id": first["model_id"]})
    assert res.status_code == 201, res.json()
    warm = wait_training(client, res.json()["id"], {"succeeded", "failed"})
    assert warm["state"] == "succeeded", warm["error"]
    assert warm["options"]["init_model_id"] == first["model_id"]
    provenance = client.get(f"/api/v1/models/{warm['model_id']}").json()["provenance"]
    assert first["id"] in provenance["init_model"]  # the first training's model directory
    assert client.get(f"/api/v1/models/{first['model_id']}").json()["provenance"]["init_model"] is None
    assert client.post("/api/v1/trainings", json={**request, "init_model_id": "nope"}).status_code == 404
    wheelbot = next(m["id"] for m in client.get("/api/v1/models").json()["items"] if m["system"] == "wheelbot")
    res = client.post("/api/v1/trainings", json={**request, "init_model_id": wheelbot})
    assert res.status_code == 422 and res.json()["errors"][0]["field"] == "init_model_id", res.json()
    # the shipped cartpole's networks are 64 wide, these settings' 16: refused at the request
    res = client.post("/api/v1/trainings", json={**request, "init_model_id": "shipped-cartpole"})
    assert res.status_code == 422 and res.json()["errors"][0]["field"] == "init_model_id", res.json()
    assert "action network" in res.json()["errors"][0]["reason"], res.json()
