"""The training service as its own process, as docker-compose runs it: `paampc serve
--no-training` leaves a queued training alone, and `paampc training-service` on the same
PostgreSQL database and the same Ray cluster (the test session's) picks it up, trains, and
registers the model that the API then serves."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from tests.helpers import ROOT, free_port, fresh_postgres_database, wait_up

TINY = {
    "action_hidden": [16],
    "sensitivity_hidden": [16],
    "epochs": 10,
    "batch_size": 16,
    "validation_instances": 1,
    "validation_states": 1,
}


def _start(args: list[str], log_path) -> subprocess.Popen:
    log = open(log_path, "w")  # noqa: SIM115 - lives with the process
    env = dict(os.environ)
    return subprocess.Popen(
        [sys.executable, "-m", "api.cli", *args],
        cwd=ROOT,
        env=env,
        start_new_session=True,
        stdout=log,
        stderr=subprocess.STDOUT,
    )


def _get(base: str, path: str) -> dict:
    return httpx.get(f"{base}/api/v1{path}").json()


@pytest.mark.slow
def test_trainings_run_in_the_separate_training_service(tmp_path, ray_address):
    url = fresh_postgres_database(f"paampc_trainer_{os.getpid()}")
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    common = ["--data-dir", str(tmp_path), "--database-url", url, "--ray-address", ray_address]
    api = _start(["serve", "--port", str(port), "--no-training", *common], tmp_path / "serve.log")
    trainer = None
    try:
        wait_up(base, api)
        body = {"system": "cartpole", "samples": 24, "shard_size": 12, "seed": 4, "check_fraction": 0.0}
        job_id = httpx.post(f"{base}/api/v1/jobs", json=body).json()["id"]
        deadline = time.monotonic() + 240
        while (job := _get(base, f"/jobs/{job_id}"))["state"] != "succeeded":
            assert job["state"] in ("queued", "running") and time.monotonic() < deadline, job
            time.sleep(0.3)
        training = httpx.post(f"{base}/api/v1/trainings", json={"dataset_id": job_id, **TINY}).json()
        time.sleep(3)
        assert _get(base, f"/trainings/{training['id']}")["state"] == "queued", "serve --no-training trained"

        trainer = _start(["training-service", *common], tmp_path / "trainer.log")
        while (row := _get(base, f"/trainings/{training['id']}"))["state"] not in ("succeeded", "failed"):
            assert trainer.poll() is None, (tmp_path / "trainer.log").read_text()[-3000:]
            assert time.monotonic() < deadline, row
            time.sleep(0.5)
        assert row["state"] == "succeeded" and row["attempts"] == 1, row
        model = _get(base, f"/models/{row['model_id']}")
        assert model["dataset_id"] == job_id and model["metrics"]["n_train"] > 0
        assert model["validation"], "the model was validated in closed loop"

        os.killpg(trainer.pid, signal.SIGTERM)
        assert trainer.wait(timeout=60) == 0
    finally:
        for proc in (trainer, api):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
