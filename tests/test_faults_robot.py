"""A robot that disappears mid-episode and comes back (issue 25), on both backends.

The rule (README, "Tuning semantics"; services/tuning.py): every ask starts or renews the lease of
the asking robot's pending trial. A trial takes its tell until ``lease_s`` + ``grace_s`` after its
last ask, whoever asked meanwhile; a later tell is 409 and changes nothing (the reward is lost).
An ask abandons every pending trial whose lease ran out, the asker's own included, so a robot
that comes back after its lease and asks gets a new trial, never its old one; the old one still
takes its tell while the grace lasts. A robot that comes back within its lease gets its own
trial again. Robots that stayed are not disturbed either way."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

PARAMETERS = [{"name": "M", "lower": 0.3, "upper": 0.7, "initial": 0.5}, {"name": "m_add", "lower": 0.0, "upper": 0.2}]


def _study(c: TestClient, lease_s: float, grace_s: float) -> str:
    body = {"system": "cartpole", "seed": 5, "parameters": PARAMETERS, "lease_s": lease_s, "grace_s": grace_s}
    res = c.post("/api/v1/studies", json=body)
    assert res.status_code == 201, res.text
    return res.json()["id"]


def _ask(c: TestClient, sid: str, robot: str) -> int:
    res = c.post(f"/api/v1/studies/{sid}/ask", json={"client_id": robot})
    assert res.status_code == 200, res.text
    return res.json()["trial_id"]


def _tell(c: TestClient, sid: str, trial: int, reward: float):
    return c.post(f"/api/v1/studies/{sid}/trials/{trial}/tell", json={"reward": reward})


def _trial(c: TestClient, sid: str, trial: int) -> dict:
    trials = {t["trial_id"]: t for t in c.get(f"/api/v1/studies/{sid}").json()["trials"]}
    return trials[trial]


def _meanwhile(c: TestClient, sid: str, robot: str, seconds: float) -> int:
    """``robot`` stays: it keeps asking (renewing its lease) for ``seconds``; its trial."""
    trial = _ask(c, sid, robot)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        assert _ask(c, sid, robot) == trial  # the same pending trial, its lease renewed
        time.sleep(0.1)
    return trial


def test_a_robot_back_after_lease_and_grace_loses_its_episode_and_gets_a_new_trial(client):
    # a lease long enough that the robot that stays renews it in time on a loaded machine
    sid = _study(client, lease_s=3.0, grace_s=1.0)
    gone = _ask(client, sid, "r1")
    stayed = _meanwhile(client, sid, "r2", seconds=4.5)  # r1 away past lease + grace
    assert _tell(client, sid, stayed, 0.3).status_code == 200
    assert _trial(client, sid, gone)["status"] == "abandoned"  # r2's asks abandoned it

    late = _tell(client, sid, gone, 0.9)
    assert late.status_code == 409 and "lease expired" in late.json()["detail"], late.text
    assert _tell(client, sid, gone, 0.9).status_code == 409  # and again: nothing changed
    study = client.get(f"/api/v1/studies/{sid}").json()
    assert _trial(client, sid, gone)["status"] == "abandoned" and _trial(client, sid, gone)["reward"] is None
    assert study["best"]["trial_id"] == stayed

    fresh = _ask(client, sid, "r1")  # back: a new trial, not the old one
    assert fresh not in (gone, stayed) and _trial(client, sid, fresh)["status"] == "pending"
    assert _tell(client, sid, fresh, 0.5).status_code == 200
    study = client.get(f"/api/v1/studies/{sid}").json()
    assert study["best"]["trial_id"] == fresh
    told = sorted(t["trial_id"] for t in study["trials"] if t["status"] == "completed")
    assert told == sorted([stayed, fresh])


def test_a_robot_back_after_its_lease_alone_gets_a_new_trial_and_may_still_tell_the_old(client):
    sid = _study(client, lease_s=0.5, grace_s=60)
    gone = _ask(client, sid, "r1")
    time.sleep(1.0)  # lease over, grace running; nobody asked meanwhile
    fresh = _ask(client, sid, "r1")  # the robot restarted and asks first: its lease is not revived
    assert fresh != gone and _trial(client, sid, gone)["status"] == "abandoned"
    assert _tell(client, sid, gone, 0.2).status_code == 200  # the episode it ran still counts
    assert _trial(client, sid, gone)["status"] == "completed"
    assert _tell(client, sid, fresh, 0.4).status_code == 200
    assert client.get(f"/api/v1/studies/{sid}").json()["best"]["trial_id"] == fresh


def test_a_robot_back_within_its_lease_gets_its_own_trial(client):
    sid = _study(client, lease_s=60, grace_s=0)
    mine = _ask(client, sid, "r1")
    other = _ask(client, sid, "r2")
    assert _ask(client, sid, "r1") == mine and other != mine
    assert _tell(client, sid, mine, 0.1).status_code == 200
