"""Eight robots on one study through a real ``paampc serve``, each asking, running a short
simulated episode and telling its reward twice (a retry with the same request id, as a robot
whose answer was lost sends it): exactly one told trial per episode, and no 5xx.

Latency is measured by bench/robots.py, never asserted here."""

from __future__ import annotations

import os
import random
import signal
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from tests.helpers import free_port, reward_of, serve, wait_up

ROBOTS = 8
EPISODES = 10


def _robot(base: str, study_id: str, name: str, statuses: list[int], lock: threading.Lock) -> list[dict]:
    """``EPISODES`` episodes of one robot: the trials it was told back, one per episode."""
    rng = random.Random(name)
    told = []

    def post(c: httpx.Client, path: str, body: dict) -> httpx.Response:
        res = c.post(path, json=body)
        with lock:
            statuses.append(res.status_code)
        assert res.status_code == 200, (path, res.status_code, res.text)
        return res

    with httpx.Client(base_url=f"{base}/api/v1/studies/{study_id}", timeout=120) as c:
        for _ in range(EPISODES):
            trial = post(c, "/ask", {"client_id": name}).json()
            # a retried ask before the tell: the same pending trial, not a second one
            again = post(c, "/ask", {"client_id": name}).json()
            assert (again["trial_id"], again["theta"]) == (trial["trial_id"], trial["theta"])
            time.sleep(rng.uniform(0.02, 0.1))  # the episode
            body = {"reward": reward_of(trial["theta"]), "request_id": uuid.uuid4().hex}
            tell = f"/trials/{trial['trial_id']}/tell"
            first, retry = post(c, tell, body).json(), post(c, tell, body).json()
            assert retry == first and first["status"] == "completed" and first["reward"] == body["reward"]
            told.append(first)
    return told


@pytest.mark.slow
def test_eight_robots_retrying_their_tells_get_one_told_trial_per_episode(tmp_path):
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(tmp_path, port, f"sqlite:///{tmp_path / 'jobs.db'}")
    try:
        wait_up(base, proc)
        with httpx.Client(base_url=f"{base}/api/v1", timeout=60) as api:
            created = api.post("/studies", json={"system": "cartpole", "seed": 0})
            assert created.status_code == 201, created.text
            study_id = created.json()["id"]

            statuses: list[int] = []
            lock = threading.Lock()
            names = [f"robot-{i}" for i in range(ROBOTS)]
            with ThreadPoolExecutor(ROBOTS) as pool:
                runs = [pool.submit(_robot, base, study_id, n, statuses, lock) for n in names]
                told = {n: run.result() for n, run in zip(names, runs, strict=True)}

            assert len(statuses) == ROBOTS * EPISODES * 4 and not [s for s in statuses if s >= 500]
            page = api.get(f"/studies/{study_id}/trials", params={"limit": 500})
            assert page.status_code == 200, page.text
            trials = page.json()["items"]
            # one trial per episode: no retried ask or tell made another, and each was told once
            assert page.json()["total"] == len(trials) == ROBOTS * EPISODES
            assert all(t["status"] == "completed" for t in trials)
            by_id = {t["trial_id"]: t for t in trials}
            assert len(by_id) == ROBOTS * EPISODES
            for name, episodes in told.items():
                assert len({t["trial_id"] for t in episodes}) == EPISODES
                for t in episodes:
                    stored = by_id[t["trial_id"]]
                    assert (stored["robot_id"], stored["reward"], stored["theta"]) == (name, t["reward"], t["theta"])
            study = api.get(f"/studies/{study_id}").json()
            assert study["best"]["reward"] == max(t["reward"] for t in trials)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
