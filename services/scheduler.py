"""Scheduler: moves queued shards onto Ray, records every outcome durably, retries lost
attempts, stops cancelled jobs, and resumes whatever a restart left behind.

All state lives in the job store; the scheduler's memory holds only the object refs of the
tasks it has in flight, so killing it loses nothing but those attempts, which it re-runs.

The database may go away under it (a PostgreSQL restart): a step that cannot reach it keeps every
task in flight, and an outcome it could not record stays in flight until it can; then it queues
again what it had claimed but not dispatched. A dataset store that is full fails the attempt
with :class:`workers.errors.StoreFullError`: the shard is queued again without counting the
attempt, and no shard is dispatched for a back-off (1 s, doubling to a minute, reset by the next
commit), so a job waits for space instead of failing, and goes on by itself once there is some.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import ray
from ray.exceptions import RayError, RayTaskError
from sqlalchemy.exc import SQLAlchemyError

from services.background import BackgroundLoop
from services.dataset_store import Dataset
from services.job_store import JobStore
from services.models import JobRow, ShardRow
from services.synthesis import scheduled_shard_task
from workers.errors import PaampcError, StoreFullError

log = logging.getLogger("paampc.scheduler")

FULL_BACKOFF_S = (1.0, 60.0)
"""First and longest pause of dispatch after an attempt found the dataset store full [s]."""


class Scheduler:
    """Runs in a thread of the service process.

    owner: this service instance (the leader), recorded with every attempt it dispatches.
    max_in_flight: shards running at once; None follows the cluster's CPU count.
    max_attempts: attempts per shard before the shard and its job fail.
    shard_timeout_s: an attempt still running after this is cancelled and retried; None: never.
    """

    def __init__(
        self,
        store: JobStore,
        owner: str,
        max_in_flight: int | None = None,
        max_attempts: int = 3,
        poll_s: float = 0.25,
        shard_timeout_s: float | None = None,
    ) -> None:
        self.store = store
        self.owner = owner
        self.shard_timeout_s = shard_timeout_s
        self.max_in_flight = max_in_flight
        self.max_attempts = max_attempts
        self.poll_s = poll_s
        self._in_flight: dict[ray.ObjectRef, tuple[str, int]] = {}
        self._started: dict[ray.ObjectRef, float] = {}
        """When each attempt in flight was dispatched (monotonic s), for the deadline."""
        self._loop = BackgroundLoop("scheduler", self._guarded_step, log)
        self._prepared: set[str] = set()
        self._resync = False
        """A step could not reach the database: shards it claimed may be running without a task."""
        self._full_backoff_s = 0.0
        self._paused_until = 0.0
        """No dispatch before this (monotonic s): the dataset store was full."""

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Start dispatching (again, after a :meth:`stop`): what was running has no task any more."""
        requeued = self.store.requeue_running()
        if requeued:
            log.info("resuming: %d shards that were running are queued again", requeued)
        self._loop.start()

    def stop(self) -> None:
        """Stop dispatching, cancel the tasks in flight and queue their shards again."""
        self._loop.stop()
        for ref in list(self._in_flight):
            ray.cancel(ref, force=True)
        self._in_flight.clear()
        self._started.clear()
        try:
            self.store.requeue_running()
        except SQLAlchemyError as exc:  # the next leader's start queues them again
            log.warning("stopping: cannot queue the running shards again: %s", _first_line(exc))

    @property
    def running(self) -> bool:
        """Whether the dispatch thread runs."""
        return self._loop.alive

    @property
    def in_flight(self) -> list[tuple[str, int]]:
        """(job id, shard index) of each attempt dispatched and not yet recorded."""
        return list(self._in_flight.values())

    # -- one tick ---------------------------------------------------------------------------

    def capacity(self) -> int:
        if self.max_in_flight is not None:
            return self.max_in_flight
        return max(1, int(ray.cluster_resources().get("CPU", 1)))

    def _guarded_step(self) -> None:
        """:meth:`step`, riding out a database that does not answer: the tasks in flight go on,
        and the next step that reaches it first queues again what was claimed and not dispatched."""
        try:
            if self._resync:
                keep = set(self._in_flight.values())
                n = self.store.requeue_running(owner=self.owner, keep=keep)
                self._resync = False
                if n:
                    log.info("database back: %d claimed shards without a task are queued again", n)
            self.step()
        except SQLAlchemyError as exc:
            self._resync = True
            log.warning("database unavailable, retrying: %s", _first_line(exc))
            self._loop.wait(max(self.poll_s, 1.0))

    def step(self) -> None:
        self._sync_cancellations()
        free = self.capacity() - len(self._in_flight)
        if time.monotonic() < self._paused_until:
            free = 0
        for job, shard in self.store.claim_shards(free, self.owner) if free > 0 else ():
            try:
                self._dispatch(job, shard)
            except StoreFullError as exc:
                self._store_full(job.id, shard.index, f"{type(exc).__name__}: {exc}")
            except (OSError, PaampcError) as exc:  # the dataset directory cannot be prepared
                self._attempt_failed(job.id, shard.index, f"dispatch: {type(exc).__name__}: {exc}")
        self._enforce_deadline()
        if not self._in_flight:
            self._loop.wait(self.poll_s)
            return
        refs = list(self._in_flight)
        first, _ = ray.wait(refs, num_returns=1, timeout=self.poll_s)
        if not first:
            return
        done, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        for ref in done:
            job_id, index = self._in_flight[ref]
            self._collect(ref, job_id, index)
            # only once its outcome is recorded: a database error above keeps it for the next step
            del self._in_flight[ref]
            self._started.pop(ref, None)

    def _sync_cancellations(self) -> None:
        """Cancel markers for active jobs whose cancellation is requested (the API writes them
        too; this covers requests made while the service was down or by another process)."""
        for job in self.store.cancel_requested_active():
            dataset = Dataset(Path(job.dataset_uri))
            if not dataset.is_cancelled():
                dataset.mark_cancelled()

    def _dispatch(self, job: JobRow, shard: ShardRow) -> None:
        dataset = Dataset(Path(job.dataset_uri))
        if job.id not in self._prepared:
            dataset.create_or_verify(job.id, job.spec())
            self._prepared.add(job.id)
        committed = dataset.manifest().get(shard.index)
        if committed is not None:
            # committed before a crash, but not recorded: record it, never recompute it
            self.store.mark_succeeded(job.id, shard.index, committed.__dict__)
            return
        task = scheduled_shard_task.options(name=f"synthesize_shard {job.id}/{shard.index}")
        ref = task.remote(job.spec().shard(job.id, shard.index), str(dataset.root))
        self._in_flight[ref] = (job.id, shard.index)
        self._started[ref] = time.monotonic()

    def _enforce_deadline(self) -> None:
        """Cancel attempts older than ``shard_timeout_s``; they are retried like a lost worker."""
        if self.shard_timeout_s is None:
            return
        now = time.monotonic()
        for ref, started in list(self._started.items()):
            if now - started > self.shard_timeout_s:
                job_id, index = self._in_flight.pop(ref)
                del self._started[ref]
                ray.cancel(ref, force=True)
                self._attempt_failed(job_id, index, f"deadline: still running after {self.shard_timeout_s:g} s")

    def _collect(self, ref: ray.ObjectRef, job_id: str, index: int) -> None:
        try:
            result = ray.get(ref)
        except RayTaskError as exc:  # an exception in the task body (not a sample: those are rows)
            if isinstance(exc.cause, StoreFullError):
                self._store_full(job_id, index, f"{type(exc.cause).__name__}: {exc.cause}")
            else:
                self._attempt_failed(job_id, index, f"task error: {exc.cause!r}")
            return
        except RayError as exc:  # worker process or node died, object lost
            self._attempt_failed(job_id, index, f"worker lost: {type(exc).__name__}: {str(exc).splitlines()[0]}")
            return
        if result.get("cancelled"):
            self.store.mark_cancelled(job_id, index)
        else:
            self.store.mark_succeeded(job_id, index, result)
            self._full_backoff_s = 0.0

    def _store_full(self, job_id: str, index: int, error: str) -> None:
        """The store had no room for shard ``index``: queue it again uncounted, pause dispatch."""
        self.store.mark_store_full(job_id, index, error)
        lo, hi = FULL_BACKOFF_S
        self._full_backoff_s = min(hi, max(lo, 2 * self._full_backoff_s))
        self._paused_until = time.monotonic() + self._full_backoff_s
        log.warning("shard %s/%d: %s; dispatch paused %g s", job_id, index, error, self._full_backoff_s)

    def _attempt_failed(self, job_id: str, index: int, error: str) -> None:
        state = self.store.mark_attempt_failed(job_id, index, error, self.max_attempts)
        log.warning("shard %s/%d attempt failed (%s): %s", job_id, index, state.value, error)


def _first_line(exc: BaseException) -> str:
    """The driver's own first line of a database error (SQLAlchemy's adds the statement)."""
    text = str(getattr(exc, "orig", None) or exc)
    return text.splitlines()[0] if text else type(exc).__name__
