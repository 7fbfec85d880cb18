"""The next suggestions of a study: computed from its trials (TuRBO, Sobol or an Optuna sampler), and precomputed in
the background after every change so that an ask only looks them up.

A robot takes seconds to run an episode, a TuRBO step (GP fit and Thompson sampling) a fraction
of a second, so after a tell the next θ is usually ready before the robot asks; an ask that
comes sooner waits for the computation under way instead of starting a second one. Every
computation runs on a bounded pool with a bounded queue, so parallel asks of many studies hold
a fixed number of GP fits in memory, and a full queue refuses the ask (503, Retry-After).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np
from sqlalchemy import Row
from sqlalchemy.orm import Session

from services.background import BackgroundLoop
from services.models import StudyRow, TrialRow
from workers.errors import ServiceBusyError
from workers.optuna_samplers import OPTUNA_STRATEGIES, optuna_suggest
from workers.turbo import TurboSettings, replay, sobol_batch, turbo_suggest_batch

log = logging.getLogger("paampc.tuning")

PENDING, COMPLETED, FAILED, ABANDONED = "pending", "completed", "failed", "abandoned"


def to_unit(params: list[dict], theta: dict[str, float]) -> np.ndarray:
    """θ (by name) → the point in the unit cube of the study's bounds, shape (d,)."""
    return np.array([(theta[p["name"]] - p["lower"]) / (p["upper"] - p["lower"]) for p in params])


def from_unit(params: list[dict], x: np.ndarray) -> dict[str, float]:
    """A point of the unit cube (d,) → θ by name."""
    return {p["name"]: float(p["lower"] + xi * (p["upper"] - p["lower"])) for p, xi in zip(params, x, strict=True)}


def turbo_settings(study: StudyRow) -> TurboSettings:
    """The study's TuRBO settings; its failure reward is the plateau (episodes that did not work)."""
    return TurboSettings(**{"plateau_reward": study.failure_reward, **(study.settings or {})})


def suggest(study: StudyRow, trials: Sequence[TrialRow | Row], k: int = 1) -> np.ndarray:
    """The next ``k`` points of the study in the unit cube, shape (k, d), distinct and from one
    GP fit; deterministic in (seed, trials), and the first k' rows of any larger k. ``trials``:
    the study's trials by number, ORM objects or rows with their number, status, reward, x and
    told_seq."""
    params = study.parameters
    dim, number = len(params), study.n_trials
    initial = to_unit(params, {p["name"]: p["initial"] for p in params})
    seed = (study.seed * 1_000_003 + number) % (2**31)
    if study.strategy == "sobol":  # consecutive points; trial 0 is the initial point
        if number == 0:
            return np.vstack([initial[None, :], sobol_batch(0, k - 1, dim, study.seed)])
        return sobol_batch(number - 1, k, dim, study.seed)
    told = sorted((t for t in trials if t.status in (COMPLETED, FAILED)), key=lambda t: t.told_seq or 0)
    waiting = [t for t in trials if t.status == PENDING]
    first = [initial[None, :]] if number == 0 or (not told and not waiting) else []
    if len(first) == k:
        return first[0]
    if study.strategy in OPTUNA_STRATEGIES:  # failed trials carry the failure reward already
        x = np.array([t.x for t in told]).reshape(-1, dim)
        pending = np.array([t.x for t in waiting] + [f[0] for f in first]).reshape(-1, dim)
        rest = optuna_suggest(study.strategy, x, np.array([t.reward for t in told]), pending, seed, k - len(first))
        return np.vstack([*first, rest])
    settings = turbo_settings(study)
    state = replay([t.reward for t in told], dim, settings)
    x = np.array([t.x for t in told]).reshape(-1, dim)
    y = np.array([t.reward for t in told])
    failed = np.array([t.status == FAILED for t in told], dtype=bool)
    pending = np.array([t.x for t in waiting]).reshape(-1, dim)
    ws = study.warm_start
    source = None if not ws else (np.array(ws["x"]).reshape(-1, dim), np.array(ws["y"]))
    if not told and source is not None:  # only pending points: the source decides
        x, y, failed = np.zeros((0, dim)), np.zeros(0), np.zeros(0, dtype=bool)
    elif not told:  # only pending points: spread around the initial point
        x, y, failed = initial[None, :], np.zeros(1), np.zeros(1, dtype=bool)
        # the initial point stands in as the observation; pending as well, it would count
        # twice and the design would skip its first point
        pending = np.array([t.x for t in waiting if t.number != 0]).reshape(-1, dim)
    rest = turbo_suggest_batch(
        x, y, pending, state, settings, seed, k - len(first), failed=failed, design_seed=study.seed, source=source
    )
    return np.vstack([*first, rest])


_WARM = threading.Lock()
_warmed = False


def warm_up() -> None:
    """One small TuRBO step past the design, once per process (later calls return at once).

    The first step of a process imports torch, BoTorch and GPyTorch and pays their first calls:
    1.7 s of import alone on a loaded 2-core machine, which the first robots to ask waited for
    (bench/robots.py: 8 robots' first asks took 1.8-2.1 s). The service runs this at start-up."""
    global _warmed
    with _WARM:
        if _warmed:
            return
        dim, n = 2, 8
        x = np.random.default_rng(0).uniform(size=(n, dim))
        y = -np.sum((x - 0.5) ** 2, axis=1)
        settings = TurboSettings()
        turbo_suggest_batch(x, y, np.zeros((0, dim)), replay(list(y), dim, settings), settings, 0, 1)
        _warmed = True


POOL_WORKERS = 2
"""Suggestion computations at once, across all studies (threads ``paampc-suggest-<i>``): each
holds a GP fit and its sample paths, so this bounds the memory they take whatever the number of
studies and robots asking."""
POOL_QUEUE = 32
"""Computations that may wait for a worker; an ask that needs one more is refused with
:class:`~workers.errors.ServiceBusyError` (HTTP 503 with Retry-After)."""
RETRY_AFTER_S = 2
"""What a refused ask is told to wait before asking again."""


def _trim_heap() -> None:
    """Give the C heap's free pages back to the system (glibc's malloc_trim), once no computation
    runs: a step's tensors are freed into the allocator's arenas, which otherwise keep them."""
    with contextlib.suppress(OSError, AttributeError):  # not glibc: nothing to trim this way
        ctypes.CDLL("libc.so.6").malloc_trim(0)


class _Flight:
    """One suggestion computation: the next ``k`` points of a study at ``version``."""

    def __init__(self, study_id: str, version: int, k: int, run: Callable[[], np.ndarray], shared: bool) -> None:
        self.study_id, self.version, self.k, self.run, self.shared = study_id, version, k, run, shared
        self.done = False
        self.result: np.ndarray | None = None
        self.error: BaseException | None = None


class SuggestionCache:
    """Per study, the next suggestions at its current version, computed by a bounded pool.

    ``read(study_id)`` gives (study, trials) from the store in one transaction; the cache holds
    (version, (k, d) points) per study, k the size of the study's last batch ask. Every
    computation runs on one of ``workers`` threads, at most ``queue`` waiting for one; the
    computation of a study at a version is shared by every ask that needs it (and by the
    precompute after a change), so concurrent asks of one study cost one step."""

    def __init__(
        self,
        read: Callable[[Session, str], tuple[StudyRow, Sequence[TrialRow | Row]]],
        session,
        workers: int | None = None,
        queue: int | None = None,
    ) -> None:
        """``workers``, ``queue``: default POOL_WORKERS, POOL_QUEUE."""
        workers = POOL_WORKERS if workers is None else workers
        self._read, self._session = read, session
        self._cache: dict[str, tuple[int, np.ndarray]] = {}
        self._batch: dict[str, int] = {}
        """study → new trials its last ask made: how many the precompute prepares."""
        self._work = threading.Condition()
        self._queue: deque[str | _Flight] = deque()
        """Waiting work: a study id (precompute it as it is when a worker takes it) or a flight."""
        self._queue_max = POOL_QUEUE if queue is None else queue
        self._dirty: set[str] = set()
        """Studies with a precompute in the queue."""
        self._flights: dict[str, _Flight] = {}
        """study → its shared computation, queued or running."""
        self._busy = 0
        """Workers computing now."""
        self._stopping = False
        self._loops = [
            BackgroundLoop(f"suggest-{i}", self._work_next, log, join_timeout_s=10) for i in range(max(1, workers))
        ]
        for loop in self._loops:
            loop.start()

    def close(self) -> None:
        with self._work:
            self._stopping = True
            self._work.notify_all()
        for loop in self._loops:
            loop.stop(wake=self._wake)

    def _wake(self) -> None:
        with self._work:
            self._work.notify_all()

    def changed(self, study_id: str, batch: int | None = None) -> None:
        """The study changed (its version moved on): prepare its next suggestions, ``batch`` of them
        if given (an ask made that many), else as many as last time. With the queue full, the
        next ask computes them instead."""
        with self._work:
            if batch is not None:
                self._batch[study_id] = batch
            if study_id in self._dirty or self._stopping:
                return  # the queued precompute reads the study as it is when it runs
            if len(self._queue) >= self._queue_max:
                log.info("suggestion queue full; study %s is computed when it is asked", study_id)
                return
            self._dirty.add(study_id)
            self._queue.append(study_id)
            self._work.notify_all()

    def _coming(self, study: StudyRow, k: int) -> bool:
        """Whether suggestions for the study are queued or being computed (lock held)."""
        if self._stopping or (k > self._batch.get(study.id, 1) and study.id not in self._flights):
            return False
        return study.id in self._dirty or study.id in self._flights

    def _cached(self, study: StudyRow, k: int) -> np.ndarray | None:
        cached = self._cache.get(study.id)
        if cached is not None and cached[0] == study.version and len(cached[1]) >= k:
            return cached[1][:k]
        return None

    def get(self, study: StudyRow, k: int, wait_s: float = 0.0) -> np.ndarray | None:
        """The next ``k`` suggestions of ``study`` at its version, (k, d), if computed or (within
        ``wait_s``) queued or being computed now; else None."""
        deadline = time.monotonic() + wait_s
        with self._work:
            while True:
                found = self._cached(study, k)
                if found is not None:
                    return found
                left = deadline - time.monotonic()
                if not self._coming(study, k) or left <= 0:
                    return None
                self._work.wait(left)

    def compute(
        self, study: StudyRow, trials: Callable[[], Sequence[TrialRow | Row]], k: int, shared: bool = True
    ) -> np.ndarray:
        """The next ``k`` suggestions of ``study`` as it is in the caller's transaction: the cached
        ones, else those of the computation under way for its version, else a new computation on
        the pool (``trials()`` read here, in the caller's transaction). ``shared`` False: the
        caller's pending set is not the version's (a lease just expired): computed for it alone,
        neither joined nor cached. Raises ServiceBusyError when the pool's queue is full."""
        with self._work:
            flight = self._joinable(study, k) if shared else None
            if shared and flight is None and (found := self._cached(study, k)) is not None:
                return found
        if flight is None:
            rows = trials()
            with self._work:
                flight = self._joinable(study, k) if shared else None
                if flight is None:
                    flight = _Flight(study.id, study.version, k, lambda: suggest(study, rows, k), shared)
                    if self._stopping:  # closing: no worker takes it
                        self._run(flight)
                    else:
                        if len(self._queue) >= self._queue_max:
                            raise ServiceBusyError("suggestion computations", self._queue_max, RETRY_AFTER_S)
                        self._queue.append(flight)
                        if shared:
                            self._flights[study.id] = flight
                        self._work.notify_all()
        with self._work:
            while not flight.done:
                self._work.wait()
        if flight.error is not None:
            raise flight.error
        return flight.result[:k]  # type: ignore[index]

    def _joinable(self, study: StudyRow, k: int) -> _Flight | None:
        """The study's shared computation for its version and at least k points (lock held)."""
        flight = self._flights.get(study.id)
        if flight is not None and flight.version == study.version and flight.k >= k and flight.error is None:
            return flight
        return None

    def _run(self, flight: _Flight) -> None:
        """Compute the flight here, cache its result if shared, wake who waits for it."""
        try:
            flight.result = flight.run()
        except Exception as exc:  # handed to every waiter
            flight.error = exc
        with self._work:
            flight.done = True
            if flight.shared and flight.error is None:
                # a slower computation for an older version does not replace a newer one
                current = self._cache.get(flight.study_id)
                if current is None or current[0] <= flight.version:
                    self._cache[flight.study_id] = (flight.version, flight.result)
            if self._flights.get(flight.study_id) is flight:
                del self._flights[flight.study_id]
            self._work.notify_all()

    def precompute(self, study_id: str) -> None:
        """Compute and cache the suggestions the next ask will get (here, in this thread)."""
        k = self._batch.get(study_id, 1)
        with self._session() as s:
            study, trials = self._read(s, study_id)
            with self._work:
                if study.state != "open" or self._cached(study, k) is not None or self._joinable(study, k):
                    return  # ready, or another computes it
                flight = _Flight(study.id, study.version, k, lambda: suggest(study, trials, k), True)
                self._flights[study.id] = flight
            self._run(flight)
        if flight.error is not None:
            raise flight.error

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """True once no computation is queued or running (tests and benchmarks)."""
        deadline = time.monotonic() + timeout
        with self._work:
            while self._queue or self._busy or self._flights:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._work.wait(left)
        return True

    def _work_next(self) -> None:
        """One worker's step: wait for queued work (or :meth:`close`) and do it."""
        with self._work:
            # the stop flag is read under the lock that close's wake takes: no lost wake-up
            while not self._queue and not self._stopping:
                self._work.wait()
            if self._stopping:
                return
            task = self._queue.popleft()
            self._busy += 1
            if isinstance(task, str):
                self._dirty.discard(task)
        try:
            if isinstance(task, str):
                self.precompute(task)
            else:
                self._run(task)
        except Exception:
            study_id = task if isinstance(task, str) else task.study_id
            log.exception("computing the next suggestion of study %s failed", study_id)
        finally:
            with self._work:
                self._busy -= 1
                idle = not self._queue and not self._busy
                self._work.notify_all()
            if idle:
                _trim_heap()
