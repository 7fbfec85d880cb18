"""One contract suite for the job store, run against SQLite and PostgreSQL."""

from __future__ import annotations

import pytest

from services.job_store import JobStore
from services.models import JobState, ShardState
from tests.helpers import job_spec, shard_entry
from workers.errors import ConflictError, NotFoundError


@pytest.fixture
def store(database_url):
    st = JobStore(database_url)
    yield st
    st.engine.dispose()


def test_job_has_shards_and_derived_progress(store):
    job, created = store.create_job(job_spec(), "/data")
    assert created and job.state == "queued" and job.dataset_uri.endswith(job.id)
    shards = store.shards(job.id)
    assert [(s.index, s.first_sample, s.n_samples) for s in shards] == [(0, 0, 2), (1, 2, 2), (2, 4, 1)]
    for sh in shards:
        ((_, claimed),) = store.claim_shards(1, "leader-a")
        assert (claimed.index, claimed.owner, claimed.attempts) == (sh.index, "leader-a", 1)
        assert store.get_job(job.id).state == "running"
        store.mark_succeeded(job.id, sh.index, shard_entry(sh.n_samples, ok=sh.n_samples - (sh.index == 0), failed=0))
    job = store.get_job(job.id)
    assert job.state == JobState.SUCCEEDED and job.finished_at is not None
    p = store.progress(job)
    assert (p.samples_done, p.accepted, p.shards_done, p.shards_total) == (5, 4, 3, 3)
    assert p.eta_s is None


def test_reopening_an_existing_database_migrates_nothing_away(store, database_url):
    job, _ = store.create_job(job_spec(), "/data")
    again = JobStore(database_url)
    assert again.get_job(job.id).samples == 5
    again.engine.dispose()


def test_idempotency_key_returns_first_job_or_conflicts(store):
    first, created = store.create_job(job_spec(), "/data", idempotency_key="k")
    second, created2 = store.create_job(job_spec(), "/data", idempotency_key="k")
    assert created and not created2 and second.id == first.id
    with pytest.raises(ConflictError, match="different body"):
        store.create_job(job_spec(samples=6), "/data", idempotency_key="k")
    assert store.list_jobs()[1] == 1


def test_list_filter_and_pagination(store):
    ids = [store.create_job(job_spec(seed=i), "/data")[0].id for i in range(5)]
    rows, total = store.list_jobs(limit=2, offset=1)
    assert total == 5 and [r.id for r in rows] == [ids[3], ids[2]]  # newest first
    store.request_cancel(ids[0])
    rows, total = store.list_jobs(state="cancelled")
    assert total == 1 and rows[0].id == ids[0]


def test_fcfs_within_priority(store):
    a = store.create_job(job_spec(samples=2), "/data")[0]
    b = store.create_job(job_spec(samples=2), "/data", priority=5)[0]
    c = store.create_job(job_spec(samples=2), "/data")[0]
    order = [(j.id, s.index) for j, s in store.claim_shards(10, "leader-a")]
    assert [jid for jid, _ in order] == [b.id, a.id, c.id]


def test_cancel_queued_and_finished(store):
    job = store.create_job(job_spec(), "/data")[0]
    store.claim_shards(1, "leader-a")
    cancelled = store.request_cancel(job.id)
    assert cancelled.cancel_requested and cancelled.state == "running"  # shard 0 still stops on its own
    assert [s.state for s in store.shards(job.id)] == ["running", "cancelled", "cancelled"]
    assert store.claim_shards(10, "leader-a") == []
    store.mark_cancelled(job.id, 0)
    assert store.get_job(job.id).state == "cancelled"
    with pytest.raises(ConflictError) as err:
        store.request_cancel(job.id)
    assert err.value.state == "cancelled"


def test_lost_attempts_retry_then_fail_the_job(store):
    job = store.create_job(job_spec(), "/data")[0]
    store.claim_shards(1, "leader-a")
    assert store.mark_attempt_failed(job.id, 0, "worker died", max_attempts=2) is ShardState.QUEUED
    store.claim_shards(1, "leader-a")  # the retried shard is first again
    assert store.mark_attempt_failed(job.id, 0, "worker died again", max_attempts=2) is ShardState.FAILED
    job = store.get_job(job.id)
    assert job.state == "failed" and "after 2 attempts: worker died again" in job.error
    assert {s.state for s in store.shards(job.id)[1:]} == {"cancelled"}


def test_requeue_running_after_restart(store):
    job = store.create_job(job_spec(), "/data")[0]
    store.claim_shards(2, "leader-a")
    assert store.requeue_running() == 2
    sh = store.shards(job.id)[1]
    assert sh.state == "queued" and sh.attempts == 1


def test_concurrent_claimers_never_take_the_same_shard(store):
    """What SKIP LOCKED guarantees on PostgreSQL (and SQLite's one writer does on SQLite)."""
    import threading

    job = store.create_job(job_spec(samples=40, shard_size=1), "/data")[0]
    barrier, taken, errors = threading.Barrier(4), [], []

    def claim(owner: str) -> None:
        barrier.wait()
        try:
            while batch := store.claim_shards(3, owner):
                taken.extend((sh.index, owner) for _, sh in batch)
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=claim, args=(f"leader-{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert sorted(i for i, _ in taken) == list(range(40))  # each shard once
    assert {(sh.index, sh.owner) for sh in store.shards(job.id)} == set(taken)


def test_unknown_ids(store):
    with pytest.raises(NotFoundError):
        store.get_job("nope")
    with pytest.raises(NotFoundError):
        store.request_cancel("nope")


def test_a_newer_version_opens_a_database_of_the_first_schema(database_url):
    from alembic import command
    from alembic.config import Config
    from sqlalchemy import inspect, text

    from services.job_store import MIGRATIONS, make_engine

    engine = make_engine(database_url)
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0001")  # the schema of the first release: jobs and shards only
        conn.execute(
            text(
                "INSERT INTO jobs (id, system, samples, shard_size, seed, check_fraction, options, priority, state,"
                " dataset_uri, cancel_requested, created_at, seq) VALUES ('old1', 'cartpole', 5, 2, 0, 0.0, '{}',"
                " 0, 'queued', '/data/old1', false, CURRENT_TIMESTAMP, 1)"
            )
        )
    assert "trainings" not in inspect(engine).get_table_names()
    engine.dispose()

    store = JobStore(database_url)  # migrates to head
    job = store.get_job("old1")
    assert job.samples == 5 and job.sampling == "uniform"
    assert {"trainings", "models"} <= set(inspect(store.engine).get_table_names())
    store.engine.dispose()
