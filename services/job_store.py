"""Durable job queue: jobs and their shards in SQL (SQLite by default, PostgreSQL by URL).

Every method commits before it returns, so what it reports is on disk. Progress is derived
from the shard records, never kept in memory.
"""

from __future__ import annotations

import uuid
from collections.abc import Collection
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import Engine, Integer, Text, cast, create_engine, event, func, select, true, update
from sqlalchemy.orm import Session, sessionmaker

from services.idempotency import create_once, request_hash
from services.models import JobRow, JobState, ShardRow, ShardState, get_or_not_found, next_seq, utcnow
from workers.errors import ConflictError, NotFoundError
from workers.job import JobSpec

MIGRATIONS = Path(__file__).with_name("migrations")
CONNECT_TIMEOUT_S = 5
"""Seconds a new PostgreSQL connection may take before it counts as the database being down."""
WAITING_FOR_SPACE = "waiting for space in the dataset store: "
"""How a job's error starts while its shards wait for a full store (cleared by the next commit)."""


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets WAL, foreign keys and a busy timeout so that the API
    and the scheduler threads can share it."""
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record) -> None:  # pragma: no cover - trivial
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        return engine
    # pre-ping: a connection the server dropped (a restart) is replaced at checkout instead of
    # failing the request that drew it; a connect timeout: a server that does not answer makes
    # /health/ready answer 503 in seconds, not after the kernel's TCP timeout
    return create_engine(url, pool_pre_ping=True, connect_args={"connect_timeout": CONNECT_TIMEOUT_S})


def migrate(engine: Engine) -> None:
    """Bring the schema to the newest revision (a later version opens an older database)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")


@dataclass(frozen=True)
class JobProgress:
    """Counts derived from durable shard records."""

    samples_total: int
    samples_done: int
    accepted: int
    failed: int
    shards_total: int
    shards_done: int
    shards_running: int
    shards_failed: int
    rate: float
    """Samples per second from the job's start to its last committed shard (0 before one)."""
    eta_s: float | None
    """Seconds to completion at that rate, None when unknown."""


class JobStore:
    """Jobs and shards; the only code that writes them."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)
        migrate(self.engine)
        self._session = sessionmaker(self.engine, expire_on_commit=False)

    def session(self) -> Session:
        return self._session()

    # -- jobs -------------------------------------------------------------------------------

    def create_job(
        self, spec: JobSpec, dataset_root: str, idempotency_key: str | None = None, priority: int = 0
    ) -> tuple[JobRow, bool]:
        """Insert a job and its shards; returns (job, created). With an idempotency key that
        was used before, returns the first job if the body is the same, else ConflictError.
        ``priority``: higher runs first; equal priorities are first come first served."""
        digest = request_hash({**spec.to_json(), "priority": priority})

        def build(s: Session) -> JobRow:
            job_id = uuid.uuid4().hex[:16]
            seq = next_seq(s, JobRow)
            job = JobRow(
                id=job_id,
                **JobRow.spec_columns(spec),
                priority=priority,
                state=JobState.QUEUED.value,
                dataset_uri=str(Path(dataset_root) / job_id),
                idempotency_key=idempotency_key,
                request_hash=digest,
                cancel_requested=False,
                created_at=utcnow(),
                seq=seq,
            )
            s.add(job)
            for i in range(spec.n_shards):
                shard = spec.shard(job_id, i)
                s.add(
                    ShardRow(
                        job_id=job_id,
                        index=i,
                        first_sample=shard.first_sample,
                        n_samples=shard.n_samples,
                        state=ShardState.QUEUED.value,
                        attempts=0,
                        n_rows=0,
                        accepted=0,
                        failed_samples=0,
                        status_counts={},
                        size_bytes=0,
                    )
                )
            return job

        return create_once(self.session, JobRow, "job", idempotency_key, digest, build)

    def get_job(self, job_id: str) -> JobRow:
        with self.session() as s:
            return get_or_not_found(s, JobRow, job_id, "job")

    def list_jobs(self, state: str | None = None, limit: int = 50, offset: int = 0) -> tuple[list[JobRow], int]:
        with self.session() as s:
            q = select(JobRow)
            count_q = select(func.count()).select_from(JobRow)
            if state is not None:
                q = q.where(JobRow.state == state)
                count_q = count_q.where(JobRow.state == state)
            rows = list(s.scalars(q.order_by(JobRow.seq.desc()).limit(limit).offset(offset)))
            return rows, int(s.scalar(count_q) or 0)

    def shards(self, job_id: str) -> list[ShardRow]:
        with self.session() as s:
            return list(s.scalars(select(ShardRow).where(ShardRow.job_id == job_id).order_by(ShardRow.index)))

    def request_cancel(self, job_id: str) -> JobRow:
        """Mark a job for cancellation: queued shards are cancelled at once, running ones stop
        between samples. A finished job cannot be cancelled."""
        with self.session() as s:
            job = get_or_not_found(s, JobRow, job_id, "job", for_update=True)
            if JobState(job.state).finished:
                raise ConflictError("job", job_id, job.state, "a finished job cannot be cancelled")
            job.cancel_requested = True
            s.execute(
                update(ShardRow)
                .where(ShardRow.job_id == job_id, ShardRow.state == ShardState.QUEUED.value)
                .values(state=ShardState.CANCELLED.value, finished_at=utcnow())
            )
            s.commit()
        self.refresh_job_state(job_id)
        return self.get_job(job_id)

    def state_counts(self) -> tuple[dict[str, int], dict[str, int], int]:
        """Jobs per state, shards per state and the samples of all committed shards: three
        aggregates, for /metrics."""
        with self.session() as s:
            jobs = {state: n for state, n in s.execute(select(JobRow.state, func.count()).group_by(JobRow.state))}
            shards = {state: n for state, n in s.execute(select(ShardRow.state, func.count()).group_by(ShardRow.state))}
            done = s.scalar(select(func.sum(ShardRow.n_rows)).where(ShardRow.state == ShardState.SUCCEEDED.value))
            return jobs, shards, int(done or 0)

    def shard_page(self, job_id: str, limit: int, offset: int) -> tuple[list[ShardRow], int]:
        """One page of a job's shards in index order, and how many the job has."""
        with self.session() as s:
            get_or_not_found(s, JobRow, job_id, "job")
            q = select(ShardRow).where(ShardRow.job_id == job_id).order_by(ShardRow.index).limit(limit).offset(offset)
            total = s.scalar(select(func.count()).where(ShardRow.job_id == job_id))
            return list(s.scalars(q)), int(total or 0)

    def progress(self, job: JobRow) -> JobProgress:
        """How far ``job`` is, from one aggregate over its shards."""
        return self.progress_of([job])[job.id]

    def progress_of(self, jobs: list[JobRow]) -> dict[str, JobProgress]:
        """The progress of each of ``jobs`` by id, from one aggregate over their shards grouped by
        job and state: no shard row is loaded."""
        totals: dict[str, dict[str, tuple[int, int, int, int, datetime | None]]] = {job.id: {} for job in jobs}
        if jobs:
            with self.session() as s:
                rows = s.execute(
                    select(
                        ShardRow.job_id,
                        ShardRow.state,
                        func.count(),
                        func.sum(ShardRow.n_rows),
                        func.sum(ShardRow.accepted),
                        func.sum(ShardRow.failed_samples),
                        func.max(ShardRow.finished_at),
                    )
                    .where(ShardRow.job_id.in_(list(totals)))
                    .group_by(ShardRow.job_id, ShardRow.state)
                )
                for job_id, state, n, n_rows, accepted, failed, last in rows:
                    totals[job_id][state] = (int(n), int(n_rows or 0), int(accepted or 0), int(failed or 0), last)
        return {job.id: _progress(job, totals[job.id]) for job in jobs}

    def status_counts(self, job_id: str) -> dict[str, int]:
        """Committed rows per solve status, summed over the job's succeeded shards in SQL
        (``json_each`` exists with the same shape in SQLite and PostgreSQL)."""
        each = func.json_each(ShardRow.status_counts).table_valued("key", "value")
        q = (
            select(each.c.key, func.sum(cast(cast(each.c.value, Text), Integer)))
            .select_from(ShardRow)
            .join(each, true())
            .where(ShardRow.job_id == job_id, ShardRow.state == ShardState.SUCCEEDED.value)
            .group_by(each.c.key)
            .order_by(each.c.key)
        )
        with self.session() as s:
            return {str(key): int(n or 0) for key, n in s.execute(q)}

    # -- scheduler side ---------------------------------------------------------------------

    def cancel_requested_active(self) -> list[JobRow]:
        """Jobs that are still queued or running although their cancellation was requested."""
        with self.session() as s:
            q = select(JobRow).where(
                JobRow.cancel_requested.is_(True),
                JobRow.state.in_([JobState.QUEUED.value, JobState.RUNNING.value]),
            )
            return list(s.scalars(q))

    def requeue_running(self, owner: str | None = None, keep: Collection[tuple[str, int]] = ()) -> int:
        """After a restart or shutdown: shards marked running have no task any more. With
        ``owner``: only the shards that ``owner`` dispatched, less those of ``keep`` ((job id,
        shard index) of the tasks it still has in flight): what a scheduler marked running but has
        no task for (claimed and not dispatched, or given up at its deadline, while the database
        was away)."""
        q = update(ShardRow).where(ShardRow.state == ShardState.RUNNING.value)
        if owner is not None:
            q = q.where(ShardRow.owner == owner)
        with self.session() as s:
            n = 0
            if owner is None or not keep:
                n = s.execute(q.values(state=ShardState.QUEUED.value)).rowcount or 0
            else:
                kept = set(keep)
                for sid, job_id, index in s.execute(
                    select(ShardRow.id, ShardRow.job_id, ShardRow.index).where(
                        ShardRow.state == ShardState.RUNNING.value, ShardRow.owner == owner
                    )
                ).all():
                    if (job_id, index) not in kept:
                        n += s.execute(q.where(ShardRow.id == sid).values(state=ShardState.QUEUED.value)).rowcount or 0
            s.commit()
            return n

    def claim_shards(self, limit: int, owner: str) -> list[tuple[JobRow, ShardRow]]:
        """Up to ``limit`` queued shards (highest priority first, then first come first served),
        marked running by ``owner``. On PostgreSQL the candidates are taken with ``FOR UPDATE
        SKIP LOCKED``; each is then claimed by a compare-and-set on its state, so two claimers
        never get the same shard on any backend (SQLite ignores the row lock)."""
        if limit <= 0:
            return []
        with self.session() as s:
            q = (
                select(ShardRow.id, ShardRow.job_id)
                .join(JobRow, ShardRow.job_id == JobRow.id)
                .where(ShardRow.state == ShardState.QUEUED.value, JobRow.cancel_requested.is_(False))
                .where(JobRow.state.in_([JobState.QUEUED.value, JobState.RUNNING.value]))
                .order_by(JobRow.priority.desc(), JobRow.seq, ShardRow.index)
                .limit(limit)
                .with_for_update(of=ShardRow, skip_locked=True)
            )
            now = utcnow()
            won = []
            for shard_id, job_id in s.execute(q).all():
                res = s.execute(
                    update(ShardRow)
                    .where(ShardRow.id == shard_id, ShardRow.state == ShardState.QUEUED.value)
                    .values(state=ShardState.RUNNING.value, attempts=ShardRow.attempts + 1, started_at=now, owner=owner)
                )
                if res.rowcount == 1:
                    won.append((job_id, shard_id))
            for job_id in {j for j, _ in won}:
                s.execute(
                    update(JobRow)
                    .where(JobRow.id == job_id, JobRow.state == JobState.QUEUED.value)
                    .values(state=JobState.RUNNING.value, started_at=func.coalesce(JobRow.started_at, now))
                )
            s.commit()
            return [(s.get_one(JobRow, j), s.get_one(ShardRow, i, populate_existing=True)) for j, i in won]

    def mark_succeeded(self, job_id: str, index: int, entry: dict) -> None:
        summary = entry["summary"]
        counts = summary["status_counts"]
        with self.session() as s:
            sh = self._shard(s, job_id, index)
            sh.state = ShardState.SUCCEEDED.value
            sh.n_rows = int(entry["n_rows"])
            sh.accepted = int(counts.get("ok", 0))
            sh.failed_samples = int(counts.get("failed", 0)) + int(counts.get("infeasible", 0))
            sh.status_counts = dict(counts)
            sh.file = entry["file"]
            sh.size_bytes = int(entry["size_bytes"])
            sh.node_id = summary.get("node_id") or None
            sh.finished_at = utcnow()
            s.execute(
                update(JobRow)
                .where(JobRow.id == job_id, JobRow.error.startswith(WAITING_FOR_SPACE, autoescape=True))
                .values(error=None)
            )
            s.commit()
        self.refresh_job_state(job_id)

    def mark_attempt_failed(self, job_id: str, index: int, error: str, max_attempts: int) -> ShardState:
        """Record a lost attempt: the shard is queued again, or fails with its job after
        ``max_attempts``."""
        with self.session() as s:
            sh = self._shard(s, job_id, index)
            sh.last_error = error
            if sh.attempts >= max_attempts:
                sh.state = ShardState.FAILED.value
                sh.finished_at = utcnow()
                job = s.get(JobRow, job_id)
                assert job is not None
                job.error = f"shard {index} failed after {sh.attempts} attempts: {error}"
            else:
                sh.state = ShardState.QUEUED.value
            state = ShardState(sh.state)
            s.commit()
        self.refresh_job_state(job_id)
        return state

    def mark_store_full(self, job_id: str, index: int, error: str) -> None:
        """Record an attempt lost to a full dataset store: the shard is queued again and the
        attempt not counted (freeing space, not retrying, is what makes it pass); the job's error
        says that it waits, until one of its shards commits."""
        with self.session() as s:
            sh = self._shard(s, job_id, index)
            sh.last_error = error
            sh.state = ShardState.QUEUED.value
            sh.attempts = max(0, sh.attempts - 1)
            job = s.get(JobRow, job_id)
            assert job is not None
            if job.error is None or job.error.startswith(WAITING_FOR_SPACE):
                job.error = WAITING_FOR_SPACE + error
            s.commit()

    def mark_cancelled(self, job_id: str, index: int) -> None:
        with self.session() as s:
            sh = self._shard(s, job_id, index)
            sh.state = ShardState.CANCELLED.value
            sh.finished_at = utcnow()
            s.commit()
        self.refresh_job_state(job_id)

    def refresh_job_state(self, job_id: str) -> JobRow:
        """Derive the job's state from its shards (and its cancel request)."""
        with self.session() as s:
            job = get_or_not_found(s, JobRow, job_id, "job", for_update=True)
            if s.scalar(
                select(func.count()).where(ShardRow.job_id == job_id, ShardRow.state == ShardState.FAILED.value)
            ):
                # a job with a failed shard cannot succeed: stop the rest of it
                s.execute(
                    update(ShardRow)
                    .where(ShardRow.job_id == job_id, ShardRow.state == ShardState.QUEUED.value)
                    .values(state=ShardState.CANCELLED.value, finished_at=utcnow())
                )
                job.cancel_requested = True
            states = set(s.scalars(select(ShardRow.state).where(ShardRow.job_id == job_id)))
            new = job.state
            if not states & {ShardState.QUEUED.value, ShardState.RUNNING.value}:
                if ShardState.FAILED.value in states:
                    new = JobState.FAILED.value
                elif states <= {ShardState.SUCCEEDED.value}:
                    new = JobState.SUCCEEDED.value
                else:
                    new = JobState.CANCELLED.value
            if new != job.state:
                job.state = new
                if JobState(new).finished:
                    job.finished_at = utcnow()
            s.commit()
            return job

    @staticmethod
    def _shard(s: Session, job_id: str, index: int) -> ShardRow:
        sh = s.scalar(select(ShardRow).where(ShardRow.job_id == job_id, ShardRow.index == index))
        if sh is None:
            raise NotFoundError("shard", f"{job_id}/{index}")
        return sh


def as_utc(ts: datetime) -> datetime:
    """SQLite returns naive datetimes for timezone-aware columns; they were stored as UTC."""
    return ts if ts.tzinfo is not None else ts.replace(tzinfo=UTC)


def _progress(job: JobRow, by_state: dict[str, tuple[int, int, int, int, datetime | None]]) -> JobProgress:
    """A job's progress from (shards, rows, accepted, failed samples, last finish) per shard
    state. The rate runs to the last committed shard (the job's end once it finished), so the
    progress of a running job changes only when a shard commits."""
    shards_done, samples_done, accepted, failed, last = by_state.get(ShardState.SUCCEEDED.value, (0, 0, 0, 0, None))
    rate = 0.0
    if job.started_at is not None and samples_done:
        end = job.finished_at or last or utcnow()
        elapsed = (as_utc(end) - as_utc(job.started_at)).total_seconds()
        rate = samples_done / elapsed if elapsed > 0 else 0.0
    remaining = job.samples - samples_done
    return JobProgress(
        samples_total=job.samples,
        samples_done=samples_done,
        accepted=accepted,
        failed=failed,
        shards_total=sum(n for n, *_ in by_state.values()),
        shards_done=shards_done,
        shards_running=by_state.get(ShardState.RUNNING.value, (0,))[0],
        shards_failed=by_state.get(ShardState.FAILED.value, (0,))[0],
        rate=rate,
        eta_s=(remaining / rate) if rate > 0 and not JobState(job.state).finished else None,
    )
