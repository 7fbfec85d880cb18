"""Tuning over a real `paampc serve` process: a simulated robot, concurrent clients, and a
real kill -9 and restart that keeps every study."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import httpx
import pytest

from api.client import TuningClient
from tests.helpers import ROOT, free_port, serve, wait_up


def _robot_sim(study: str, base: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "api.cli", "robot-sim", "--study", study, "--url", base, *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ),
    )


@pytest.mark.slow
def test_robot_sim_concurrent_clients_and_restart(tmp_path, ray_address):
    url = f"sqlite:///{tmp_path / 'jobs.db'}"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    # on the session's Ray instance: no job runs here, and the restart is of the service alone
    proc = serve(tmp_path, port, url, "--ray-address", ray_address)
    try:
        wait_up(base, proc)
        # a fresh service lists the shipped policy, read-only, with its validation
        listed = {m["id"]: m for m in httpx.get(f"{base}/api/v1/models").json()["items"] if m["shipped"]}
        assert set(listed) == {"shipped-cartpole", "shipped-wheelbot"}
        shipped = listed["shipped-cartpole"]
        assert shipped["training_id"] is None
        assert shipped["validation"]["nominal_hanging"]["success_rate"] == 1.0
        body = {"system": "cartpole", "seed": 5, "model_id": "shipped-cartpole"}
        study = httpx.post(f"{base}/api/v1/studies", json=body).json()
        sid = study["id"]
        # the first trial is θ_nom; on the nominal plant the study's (shipped) policy swings up,
        # fetched from the service: no model path needed
        res = _robot_sim(sid, base, "--nominal", "--episodes", "1")
        assert res.returncode == 0, res.stderr
        episode = json.loads(res.stdout.splitlines()[-1])
        assert episode["trial_id"] == 0 and not episode["crashed"] and episode["reward"] > 0.6
        # --deterministic: noise-free episodes, equal on two studies; the noisy one above differs
        quiet = []
        for _ in range(2):
            other_id = httpx.post(f"{base}/api/v1/studies", json=body).json()["id"]
            res = _robot_sim(other_id, base, "--nominal", "--deterministic")
            assert res.returncode == 0, res.stderr
            quiet.append(json.loads(res.stdout.splitlines()[-1])["reward"])
        assert quiet[0] == quiet[1] != episode["reward"]
        other = httpx.post(f"{base}/api/v1/studies", json={"system": "wheelbot", "model_id": "shipped-cartpole"})
        assert other.status_code == 422 and other.json()["errors"][0]["field"] == "model_id"
        wheelbot = httpx.post(f"{base}/api/v1/studies", json={"system": "wheelbot"}).json()
        # no model named: the robot fetches the wheelbot's shipped policy, which stays up on the nominal plant
        shipped_wheelbot = _robot_sim(wheelbot["id"], base, "--nominal", "--episodes", "1")
        assert shipped_wheelbot.returncode == 0, shipped_wheelbot.stderr
        assert not json.loads(shipped_wheelbot.stdout.splitlines()[-1])["crashed"]
        wrong = _robot_sim(wheelbot["id"], base, "--model", str(ROOT / "models" / "cartpole"))
        assert wrong.returncode == 2 and "--model" in wrong.stderr and "cartpole" in wrong.stderr
        with TuningClient(base, sid, "robot-a") as a, TuningClient(base, sid, "robot-b") as b:
            ta, tb = a.ask(), b.ask()
            assert ta.trial_id != tb.trial_id and ta.theta != tb.theta
            assert a.ask().trial_id == ta.trial_id  # asking again before telling: the same trial
            a.tell(ta.trial_id, 0.5)
        before = httpx.get(f"{base}/api/v1/studies/{sid}").json()
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    proc = serve(tmp_path, port, url, "--ray-address", ray_address)
    try:
        wait_up(base, proc)
        after = httpx.get(f"{base}/api/v1/studies/{sid}").json()
        assert after["trials"] == before["trials"] and after["trust_region"] == before["trust_region"]
        with TuningClient(base, sid, "robot-b") as b:
            assert b.ask().trial_id == tb.trial_id  # its lease survived the restart
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
