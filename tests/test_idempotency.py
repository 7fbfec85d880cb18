"""One Idempotency-Key, one record: concurrent creates of jobs, trainings and studies with the
same key give one row and the same object to every caller, on SQLite and PostgreSQL."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import pytest
from sqlalchemy import func, select

from services.job_store import JobStore
from services.models import JobRow, StudyRow, TrainingRow
from services.training_service import TrainingStore
from services.tuning import TuningEngine
from tests.helpers import job_spec, shard_entry
from workers.errors import ConflictError
from workers.training import TrainingSettings

CALLERS = 8
"""Concurrent requests per key: enough that several pass the look-up before one commits."""

STUDY = {"system": "cartpole", "strategy": "sobol", "seed": 0, "failure_reward": 0.0, "lease_s": 600, "grace_s": 300}


@pytest.fixture
def store(database_url):
    st = JobStore(database_url)
    yield st
    st.engine.dispose()


def all_at_once(create: Callable[[], tuple[object, bool]]) -> list[tuple[object, bool]]:
    """Run ``create`` in CALLERS threads released together; re-raise the first failure."""
    barrier = threading.Barrier(CALLERS)
    results: list[tuple[object, bool]] = []
    errors: list[BaseException] = []

    def call() -> None:
        barrier.wait()
        try:
            results.append(create())
        except BaseException as exc:  # handed to the test thread, which re-raises it
            errors.append(exc)

    threads = [threading.Thread(target=call) for _ in range(CALLERS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return results


def assert_one_record(store: JobStore, table: type, results: list[tuple[object, bool]], key: str) -> None:
    assert sum(created for _, created in results) == 1
    assert len({row.id for row, _ in results}) == 1
    with store.session() as s:
        assert s.scalar(select(func.count()).select_from(table).where(table.idempotency_key == key)) == 1


def finished_job(store: JobStore) -> JobRow:
    """A dataset with one committed shard: what a training needs to be accepted."""
    job, _ = store.create_job(job_spec(), "/data")
    store.claim_shards(1, "leader")
    store.mark_succeeded(job.id, 0, shard_entry(2, ok=2))
    return job


def test_concurrent_job_creates_with_one_key(store):
    results = all_at_once(lambda: store.create_job(job_spec(), "/data", idempotency_key="job-key"))
    assert_one_record(store, JobRow, results, "job-key")
    assert len(store.shards(results[0][0].id)) == 3  # the winner's shards only


def test_concurrent_training_creates_with_one_key(store, tmp_path: Path):
    trainings = TrainingStore(store)
    dataset_id, settings = finished_job(store).id, TrainingSettings(epochs=1)
    results = all_at_once(lambda: trainings.create(dataset_id, settings, False, tmp_path, "training-key"))
    assert_one_record(store, TrainingRow, results, "training-key")


def test_concurrent_study_creates_with_one_key(store):
    engine = TuningEngine(store)
    try:
        results = all_at_once(lambda: engine.create_study({**STUDY, "parameters": None}, "study-key"))
    finally:
        engine.close()
    assert_one_record(store, StudyRow, results, "study-key")


def test_concurrent_creates_with_one_key_and_different_bodies_conflict(store):
    """Every caller but the winner sent another body: each of those gets a 409, none a 500."""
    seeds = iter(range(CALLERS))
    lock = threading.Lock()

    def create() -> tuple[object, bool]:
        with lock:
            seed = next(seeds)
        try:
            return store.create_job(job_spec(seed=seed), "/data", idempotency_key="shared")
        except ConflictError as exc:
            return exc, False

    results = all_at_once(create)
    winners = [row for row, created in results if created]
    conflicts = [err for err, _ in results if isinstance(err, ConflictError)]
    assert len(winners) == 1 and len(conflicts) == CALLERS - 1
    assert {err.id for err in conflicts} == {winners[0].id}
