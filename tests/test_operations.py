"""Operations against real apps: settings from PAAMPC_* variables (flags override, the database
URL stays secret), liveness and readiness, and /metrics scraped and parsed as Prometheus does."""

from __future__ import annotations

import argparse
import os

from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import create_engine, text

from api.app import create_app
from api.settings import EnvSettings, redacted
from services.service import SynthesisService
from tests.helpers import POSTGRES_ADMIN_URL, fresh_postgres_database


def test_settings_come_from_the_environment_and_flags_override(monkeypatch, tmp_path):
    monkeypatch.setenv("PAAMPC_DATABASE_URL", "postgresql+psycopg://paampc:s3cret@db:5432/paampc")
    monkeypatch.setenv("PAAMPC_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("RAY_ADDRESS", "ray-head:6379")
    monkeypatch.setenv("PAAMPC_MAX_IN_FLIGHT", "7")
    env = EnvSettings()
    assert "s3cret" not in repr(env) and "s3cret" not in str(env.model_dump())
    service = env.service()
    assert service.database_url.endswith("s3cret@db:5432/paampc") and service.data_dir == tmp_path
    assert (service.ray_address, service.max_in_flight, service.max_attempts) == ("ray-head:6379", 7, 3)
    assert redacted(service.database_url) == "postgresql+psycopg://paampc:***@db:5432/paampc"
    flags = argparse.Namespace(max_in_flight=2, ray_address=None, database_url="sqlite:///x.db")
    overridden = env.with_flags(flags).service()
    assert (overridden.max_in_flight, overridden.ray_address, overridden.database_url) == (
        2,
        "ray-head:6379",
        "sqlite:///x.db",
    )


def test_live_and_ready_and_metrics_from_a_real_app(tmp_path):
    service = SynthesisService(EnvSettings(data_dir=tmp_path).service(), start_scheduler=False)
    try:
        with TestClient(create_app(service=service)) as client:
            assert client.get("/api/v1/health/live").json()["status"] == "ok"
            assert client.get("/api/v1/health/ready").status_code == 200
            assert client.get("/api/v1/health").status_code == 200
            job = client.post("/api/v1/jobs", json={"system": "cartpole", "samples": 6, "shard_size": 2}).json()
            client.get(f"/api/v1/jobs/{job['id']}")
            scraped = client.get("/metrics")
            assert scraped.headers["content-type"].startswith("text/plain")
            families = {f.name: f for f in text_string_to_metric_families(scraped.text)}
            jobs = {s.labels["state"]: s.value for s in families["paampc_jobs"].samples}
            assert jobs["queued"] == 1 and jobs["running"] == 0
            assert {s.labels["state"]: s.value for s in families["paampc_shards"].samples} == {"queued": 3}
            assert families["paampc_samples_committed"].samples[0].value == 0
            timed = {
                (s.labels["method"], s.labels["route"])
                for s in families["paampc_http_request_duration_seconds"].samples
                if s.name.endswith("_count")
            }
            assert ("GET", "/jobs/{job_id}") in timed and ("POST", "/jobs") in timed
    finally:
        service.close()


def test_ready_is_503_with_the_reason_when_the_database_is_gone(tmp_path):
    name = f"paampc_test_ready_{os.getpid()}"  # a run beside this one has its own
    url = fresh_postgres_database(name)
    service = SynthesisService(EnvSettings(data_dir=tmp_path, database_url=url).service(), start_scheduler=False)
    try:
        with TestClient(create_app(service=service)) as client:
            assert client.get("/api/v1/health/ready").status_code == 200
            service.jobs.engine.dispose()
            admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
            with admin.connect() as conn:
                conn.execute(text(f'DROP DATABASE "{name}" WITH (FORCE)'))
            admin.dispose()
            res = client.get("/api/v1/health/ready")
            assert res.status_code == 503 and res.json()["reasons"][0].startswith("database unreachable")
            assert client.get("/api/v1/health/live").status_code == 200
    finally:
        service.close()
