"""POST /studies/{id}/trials: a θ tried by hand, told with its reward or crash, counts like an asked
trial (TuRBO's replay included); a θ off the study's parameters or bounds is a 422 naming the field,
a closed study a 409, a repeat of a request id the first trial. On SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

PARAMETERS = [{"name": "M", "lower": 0.3, "upper": 0.7, "initial": 0.5}, {"name": "m_add", "lower": 0.0, "upper": 0.2}]


def _study(client: TestClient) -> str:
    res = client.post("/api/v1/studies", json={"system": "cartpole", "seed": 3, "parameters": PARAMETERS})
    assert res.status_code == 201
    return res.json()["id"]


def test_an_added_trial_is_told_and_replayed_like_an_asked_one(client):
    asked, added = _study(client), _study(client)
    trial = client.post(f"/api/v1/studies/{asked}/ask", json={"client_id": "robot"}).json()
    client.post(f"/api/v1/studies/{asked}/trials/{trial['trial_id']}/tell", json={"reward": 0.4})

    res = client.post(f"/api/v1/studies/{added}/trials", json={"theta": trial["theta"], "reward": 0.4})
    assert res.status_code == 201
    body = res.json()
    assert (body["trial_id"], body["theta"], body["status"], body["reward"]) == (0, trial["theta"], "completed", 0.4)
    assert body["client_id"] == "manual" and body["finished_at"] is not None

    a, b = (client.get(f"/api/v1/studies/{s}").json() for s in (asked, added))
    assert a["trust_region"] == b["trust_region"] and a["trust_region"]["history"]
    assert b["best"] == {"trial_id": 0, "theta": trial["theta"], "reward": 0.4}

    # the next ask goes on after it: a new number, a θ within the bounds
    nxt = client.post(f"/api/v1/studies/{added}/ask", json={"client_id": "robot"}).json()
    assert nxt["trial_id"] == 1 and 0.3 <= nxt["theta"]["M"] <= 0.7


def test_a_crash_tried_by_hand_gets_the_failure_reward(client):
    sid = _study(client)
    failure_reward = client.get(f"/api/v1/studies/{sid}").json()["failure_reward"]
    body = {"theta": {"M": 0.7, "m_add": 0.0}, "failed": True, "reason": "fell over", "client_id": "bench-1"}
    trial = client.post(f"/api/v1/studies/{sid}/trials", json=body).json()
    assert (trial["status"], trial["reward"], trial["failure_reason"]) == ("failed", failure_reward, "fell over")
    assert trial["client_id"] == "bench-1"
    assert client.get(f"/api/v1/studies/{sid}").json()["trust_region"]["history"]


def test_a_repeat_of_its_request_id_is_the_first_trial(client):
    sid = _study(client)
    body = {"theta": {"M": 0.5, "m_add": 0.1}, "reward": 0.2, "request_id": "by-hand-1"}
    first = client.post(f"/api/v1/studies/{sid}/trials", json=body)
    again = client.post(f"/api/v1/studies/{sid}/trials", json=body)
    assert (first.status_code, again.status_code) == (201, 200) and first.json() == again.json()
    assert len(client.get(f"/api/v1/studies/{sid}").json()["trials"]) == 1


@pytest.mark.parametrize(
    ("theta", "field"),
    [
        ({"M": 0.8, "m_add": 0.1}, "theta.M"),
        ({"M": 0.5, "m_add": -0.01}, "theta.m_add"),
        ({"M": 0.5, "m_add": 0.1, "l": 0.5}, "theta.l"),
        ({"M": 0.5}, "theta"),
    ],
    ids=["above", "below", "untuned", "missing"],
)
def test_a_theta_off_the_study_is_refused_with_the_field(client, theta, field):
    sid = _study(client)
    res = client.post(f"/api/v1/studies/{sid}/trials", json={"theta": theta, "reward": 0.1})
    assert res.status_code == 422 and res.headers["content-type"] == "application/problem+json"
    assert [e["field"] for e in res.json()["errors"]] == [field]
    assert client.get(f"/api/v1/studies/{sid}").json()["trials"] == []


def test_schema_errors_closed_and_unknown_studies(client):
    sid = _study(client)
    both = client.post(f"/api/v1/studies/{sid}/trials", json={"theta": {"M": 0.5}, "reward": 1.0, "failed": True})
    neither = client.post(f"/api/v1/studies/{sid}/trials", json={"theta": {"M": 0.5, "m_add": 0.1}})
    assert both.status_code == neither.status_code == 422
    unknown = client.post("/api/v1/studies/nosuchstudy/trials", json={"theta": {"M": 0.5}, "reward": 1.0})
    assert unknown.status_code == 404
    client.post(f"/api/v1/studies/{sid}/close")
    closed = client.post(f"/api/v1/studies/{sid}/trials", json={"theta": {"M": 0.5, "m_add": 0.1}, "reward": 1.0})
    assert closed.status_code == 409 and closed.json()["type"] == "urn:paampc:problem:conflict"


def test_the_operation_is_in_the_contract(client):
    op = client.get("/openapi.json").json()["paths"]["/api/v1/studies/{study_id}/trials"]["post"]
    assert op["operationId"] == "addTrial" and {"200", "201", "404", "409", "422"} <= set(op["responses"])
    created = client.get("/openapi.json").json()["paths"]["/api/v1/studies"]["post"]["responses"]["201"]
    assert created["links"]["addTrial"]["operationId"] == "addTrial"
