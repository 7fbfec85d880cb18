"""The next suggestions of a study: computed from its trials (TuRBO or Sobol), and precomputed in
the background after every change so that an ask only looks them up.

A robot takes seconds to run an episode, a TuRBO step (GP fit and Thompson sampling) a fraction
of that to seconds, so after a tell the next θ is usually ready before the robot asks; an ask
that comes sooner waits for the computation under way instead of starting a second one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np
from sqlalchemy.orm import Session

from services.background import BackgroundLoop
from services.models import StudyRow, TrialRow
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


def suggest(study: StudyRow, trials: list[TrialRow], k: int = 1) -> np.ndarray:
    """The next ``k`` points of the study in the unit cube, shape (k, d), distinct and from one
    GP fit; deterministic in (seed, trials), and the first k' rows of any larger k."""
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
    settings = turbo_settings(study)
    state = replay([t.reward for t in told], dim, settings)
    x = np.array([t.x for t in told]).reshape(-1, dim)
    y = np.array([t.reward for t in told])
    failed = np.array([t.status == FAILED for t in told], dtype=bool)
    pending = np.array([t.x for t in waiting]).reshape(-1, dim)
    if not told:  # only pending points: spread around the initial point
        x, y, failed = initial[None, :], np.zeros(1), np.zeros(1, dtype=bool)
        # the initial point stands in as the observation; pending as well, it would count
        # twice and the design would skip its first point
        pending = np.array([t.x for t in waiting if t.number != 0]).reshape(-1, dim)
    rest = turbo_suggest_batch(
        x, y, pending, state, settings, seed, k - len(first), failed=failed, design_seed=study.seed
    )
    return np.vstack([*first, rest])


class SuggestionCache:
    """Per study, the next suggestions at its current version, kept by a background thread.

    ``read(study_id)`` gives (study, trials) from the store in one transaction; the cache holds
    (version, (k, d) points) per study, k the size of the study's last batch ask."""

    def __init__(self, read: Callable[[Session, str], tuple[StudyRow, list[TrialRow]]], session) -> None:
        self._read, self._session = read, session
        self._cache: dict[str, tuple[int, np.ndarray]] = {}
        self._batch: dict[str, int] = {}
        """study → new trials its last ask made: how many the precompute prepares."""
        self._running: set[str] = set()
        """Studies the background thread is computing for now."""
        # no lock around a computation: every suggestion draws from a torch.Generator of its
        # own (workers.turbo), so the background thread and a request may compute at once
        self._work = threading.Condition()
        self._dirty: set[str] = set()
        self._loop = BackgroundLoop("tuning", self._precompute_next, log, join_timeout_s=10)
        self._loop.start()

    def close(self) -> None:
        self._loop.stop(wake=self._wake)

    def _wake(self) -> None:
        with self._work:
            self._work.notify_all()

    def changed(self, study_id: str, batch: int | None = None) -> None:
        """The study changed (its version moved on): prepare its next suggestions, ``batch`` of them
        if given (an ask made that many), else as many as last time."""
        with self._work:
            if batch is not None:
                self._batch[study_id] = batch
            self._dirty.add(study_id)
            self._work.notify_all()

    def get(self, study: StudyRow, k: int, wait_s: float = 0.0) -> np.ndarray | None:
        """The next ``k`` suggestions of ``study`` at its version, (k, d), if computed or (within
        ``wait_s``) queued or being computed now; else None."""
        deadline = time.monotonic() + wait_s
        with self._work:
            while True:
                cached = self._cache.get(study.id)
                if cached is not None and cached[0] == study.version and len(cached[1]) >= k:
                    return cached[1][:k]
                # queued or under way: the background computes for the newest version it reads
                coming = not self._loop.stopping and (study.id in self._dirty or study.id in self._running)
                left = deadline - time.monotonic()
                if not coming or k > self._batch.get(study.id, 1) or left <= 0:
                    return None
                self._work.wait(left)

    def precompute(self, study_id: str) -> None:
        """Compute and cache the suggestions the next ask will get."""
        k = self._batch.get(study_id, 1)
        with self._session() as s:
            study, trials = self._read(s, study_id)
            if study.state != "open" or self.get(study, k) is not None:
                return
            xs = suggest(study, trials, k)
        with self._work:
            # a slower computation for an older version does not replace a newer one
            current = self._cache.get(study_id)
            if current is None or current[0] <= study.version:
                self._cache[study_id] = (study.version, xs)
            self._work.notify_all()

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """True once no precomputation is queued (tests and benchmarks)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._work:
                if not self._dirty and not self._running:
                    return True
            time.sleep(0.01)
        return False

    def _precompute_next(self) -> None:
        """Wait for a changed study (or :meth:`close`) and precompute its suggestions."""
        with self._work:
            # the stop flag is read under the lock that close's wake takes: no lost wake-up
            while not self._dirty and not self._loop.stopping:
                self._work.wait()
            if self._loop.stopping:
                return
            study_id = self._dirty.pop()
            self._running.add(study_id)
        try:
            self.precompute(study_id)
        except Exception:
            log.exception("precomputing the next suggestion of study %s failed", study_id)
        finally:
            with self._work:
                self._running.discard(study_id)
                self._work.notify_all()
