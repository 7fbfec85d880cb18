"""Polling a job costs the same at any size: progress and status counts come from SQL aggregates,
shards are paged, and job and study reads answer 304 to a client that sends back their ETag.
Against the real app over SQLite and PostgreSQL, with no scheduler (shards are committed
through the store the way the scheduler does)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.service import ServiceSettings, SynthesisService
from workers.job import JobSpec


@pytest.fixture
def service(database_url, tmp_path):
    svc = SynthesisService(ServiceSettings(data_dir=tmp_path, database_url=database_url), start_scheduler=False)
    yield svc
    svc.close()


@pytest.fixture
def client(service):
    with TestClient(create_app(service=service)) as c:
        yield c


def commit_shards(service: SynthesisService, n: int) -> None:
    """Claim ``n`` shards and commit each with 3 ok rows and the rest failed; claim one more
    and leave it running."""
    for _ in range(n):
        ((job, sh),) = service.jobs.claim_shards(1, "test")
        counts = {"ok": 3, "failed": sh.n_samples - 3}
        entry = {"n_rows": sh.n_samples, "file": "f.parquet", "size_bytes": 1, "summary": {"status_counts": counts}}
        service.jobs.mark_succeeded(job.id, sh.index, entry)
    service.jobs.claim_shards(1, "test")


def test_progress_and_status_counts_are_aggregates_of_the_shards(service, client):
    job, _ = service.jobs.create_job(JobSpec("cartpole", 95, shard_size=5, check_fraction=0.0), "/data")
    commit_shards(service, 4)
    got = client.get(f"/api/v1/jobs/{job.id}").json()
    assert "shards" not in got
    p = got["progress"]
    assert (p["samples_total"], p["samples_done"], p["accepted"], p["failed"]) == (95, 20, 12, 8)
    assert (p["shards_total"], p["shards_done"], p["shards_running"], p["shards_failed"]) == (19, 4, 1, 0)
    assert p["status_counts"] == {"failed": 8, "ok": 12}
    (listed,) = client.get("/api/v1/jobs").json()["items"]
    assert listed["progress"] == {**p, "status_counts": None}


def test_a_jobs_shards_are_paged_in_index_order(service, client):
    job, _ = service.jobs.create_job(JobSpec("cartpole", 95, shard_size=5, check_fraction=0.0), "/data")
    commit_shards(service, 2)
    first = client.get(f"/api/v1/jobs/{job.id}/shards", params={"limit": 3}).json()
    assert (first["total"], first["limit"], first["offset"]) == (19, 3, 0)
    assert [(s["index"], s["state"]) for s in first["items"]] == [(0, "succeeded"), (1, "succeeded"), (2, "running")]
    assert first["items"][0]["status_counts"] == {"ok": 3, "failed": 2}
    last = client.get(f"/api/v1/jobs/{job.id}/shards", params={"limit": 5, "offset": 17}).json()
    assert [s["index"] for s in last["items"]] == [17, 18]
    missing = client.get("/api/v1/jobs/0123456789abcdef/shards")
    assert missing.status_code == 404 and missing.headers["content-type"] == "application/problem+json"


def test_an_unchanged_job_answers_304_to_its_etag_and_a_changed_one_200(service, client):
    job, _ = service.jobs.create_job(JobSpec("cartpole", 10, shard_size=5, check_fraction=0.0), "/data")
    first = client.get(f"/api/v1/jobs/{job.id}")
    tag = first.headers["etag"]
    assert first.status_code == 200 and tag.startswith('"') and first.headers["cache-control"] == "no-cache"
    again = client.get(f"/api/v1/jobs/{job.id}", headers={"If-None-Match": f'"other", W/{tag}'})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == tag
    commit_shards(service, 1)
    changed = client.get(f"/api/v1/jobs/{job.id}", headers={"If-None-Match": tag})
    assert changed.status_code == 200 and changed.headers["etag"] != tag
    assert changed.json()["progress"]["shards_done"] == 1
    running = client.get(f"/api/v1/jobs/{job.id}", headers={"If-None-Match": changed.headers["etag"]})
    assert running.status_code == 304  # a running job's answer changes only when a shard commits


def test_an_unchanged_study_answers_304_to_its_etag(client):
    study = client.post("/api/v1/studies", json={"system": "cartpole", "seed": 0}).json()
    first = client.get(f"/api/v1/studies/{study['id']}")
    assert first.status_code == 200 and first.json()["id"] == study["id"]
    tag = first.headers["etag"]
    assert client.get(f"/api/v1/studies/{study['id']}", headers={"If-None-Match": tag}).status_code == 304
    client.post(f"/api/v1/studies/{study['id']}/ask", json={"client_id": "robot-1"})
    changed = client.get(f"/api/v1/studies/{study['id']}", headers={"If-None-Match": tag})
    assert changed.status_code == 200 and len(changed.json()["trials"]) == 1
