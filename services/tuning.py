"""Tuning engine: studies and trials in SQL, TuRBO and Sobol suggestions, leases per robot.

All optimiser state derives from the stored trials (the TuRBO state is replayed from the told
trials in the order they were told and stored with every transition), so a restart restores
every study exactly. Suggestions are deterministic in (study seed, trial number, data). One ask
may be for several robots: their trials come from one GP fit (batch Thompson sampling) and each
records the robot that runs it.
"""

from __future__ import annotations

import logging
import math
import threading
import uuid
from datetime import timedelta

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.idempotency import create_once, request_hash
from services.job_store import JobStore, as_utc
from services.models import StudyRow, TrialRow, utcnow
from workers.errors import ConflictError, InvalidInputError, NotFoundError
from workers.systems import get_system
from workers.turbo import TurboSettings, replay, sobol_batch, turbo_suggest_batch

log = logging.getLogger("paampc.tuning")

PENDING, COMPLETED, FAILED, ABANDONED = "pending", "completed", "failed", "abandoned"
MAX_BATCH = 64
"""Most robots one ask may be for (api.schemas.AskIn.q)."""


def default_parameters(system_name: str) -> list[dict]:
    """Every MPC parameter, bounded by the paper's range around θ_nom, starting at θ_nom."""
    system = get_system(system_name)
    return [
        {"name": p.name, "lower": p.nominal - p.bound, "upper": p.nominal + p.bound, "initial": p.nominal}
        for p in system.parameters
    ]


def _to_unit(params: list[dict], theta: dict[str, float]) -> np.ndarray:
    return np.array([(theta[p["name"]] - p["lower"]) / (p["upper"] - p["lower"]) for p in params])


def _from_unit(params: list[dict], x: np.ndarray) -> dict[str, float]:
    return {p["name"]: float(p["lower"] + xi * (p["upper"] - p["lower"])) for p, xi in zip(params, x, strict=True)}


def turbo_settings(study: StudyRow) -> TurboSettings:
    """The study's TuRBO settings; its failure reward is the plateau (episodes that did not work)."""
    return TurboSettings(**{"plateau_reward": study.failure_reward, **(study.settings or {})})


class TuningEngine:
    """Ask/tell on durable studies, with the next suggestion precomputed after every change."""

    def __init__(self, jobs: JobStore) -> None:
        self.session = jobs.session
        self._locks: dict[str, threading.Lock] = {}
        self._cache: dict[str, tuple[tuple, np.ndarray]] = {}
        """study → (data key, (k, d) next suggestions): the first k' ≤ k rows are a batch of k'."""
        self._batch: dict[str, int] = {}
        """study → new trials its last ask made: how many the precompute prepares."""
        self._guard = threading.Lock()
        # no lock around the computation: every suggestion draws from a torch.Generator of its
        # own (workers.turbo), so the precompute thread and a request may compute at once
        self._work = threading.Condition()
        self._dirty: set[str] = set()
        self._stop = False
        self._thread = threading.Thread(target=self._precompute_loop, name="paampc-tuning", daemon=True)
        self._thread.start()

    def close(self) -> None:
        with self._work:
            self._stop = True
            self._work.notify_all()
        self._thread.join(timeout=10)

    def _lock(self, study_id: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(study_id, threading.Lock())

    # -- studies ----------------------------------------------------------------------------

    def create_study(self, spec: dict, key: str | None = None) -> tuple[StudyRow, bool]:
        """Open a study; returns (study, created). A repeat of an idempotency ``key`` returns
        the first study (see create_once)."""
        digest = request_hash(spec)

        def build(s: Session) -> StudyRow:
            system = get_system(spec["system"])
            params = spec.get("parameters") or default_parameters(system.name)
            names = [p["name"] for p in params]
            for p in params:
                if p["name"] not in system.parameter_names:
                    raise InvalidInputError(f"parameters.{p['name']}", f"unknown parameter of {system.name}")
                if not p["lower"] < p["upper"]:
                    raise InvalidInputError(f"parameters.{p['name']}", "lower must be below upper")
                if p.get("initial") is None:
                    p["initial"] = system.theta_nominal[system.parameter_names.index(p["name"])]
                if not p["lower"] <= p["initial"] <= p["upper"]:
                    raise InvalidInputError(f"parameters.{p['name']}.initial", "must lie within the bounds")
            if len(set(names)) != len(names):
                raise InvalidInputError("parameters", "a parameter is named twice")
            study = StudyRow(
                id=uuid.uuid4().hex[:16],
                system=system.name,
                model_id=spec.get("model_id"),
                parameters=params,
                strategy=spec["strategy"],
                seed=spec["seed"],
                settings=spec.get("settings") or {},
                failure_reward=spec["failure_reward"],
                lease_s=spec["lease_s"],
                grace_s=spec["grace_s"],
                state="open",
                turbo_state=None,
                idempotency_key=key,
                request_hash=digest,
                created_at=utcnow(),
                seq=(s.scalar(select(func.max(StudyRow.seq))) or 0) + 1,
            )
            study.turbo_state = replay([], len(params), turbo_settings(study)).to_json()
            s.add(study)
            return study

        study, created = create_once(self.session, StudyRow, "study", key, digest, build)
        if created:
            self._mark_dirty(study.id)
        return study, created

    def get_study(self, study_id: str) -> StudyRow:
        with self.session() as s:
            study = s.get(StudyRow, study_id)
            if study is None:
                raise NotFoundError("study", study_id)
            return study

    def list_studies(self, limit: int = 50, offset: int = 0) -> tuple[list[StudyRow], int]:
        """Studies, newest first, and how many there are."""
        with self.session() as s:
            total = s.scalar(select(func.count()).select_from(StudyRow)) or 0
            rows = s.scalars(select(StudyRow).order_by(StudyRow.seq.desc()).limit(limit).offset(offset))
            return list(rows), total

    def trials(self, study_id: str) -> list[TrialRow]:
        with self.session() as s:
            return list(s.scalars(select(TrialRow).where(TrialRow.study_id == study_id).order_by(TrialRow.number)))

    def close_study(self, study_id: str) -> StudyRow:
        with self._lock(study_id), self.session() as s:
            study = s.get(StudyRow, study_id)
            if study is None:
                raise NotFoundError("study", study_id)
            study.state = "closed"
            for t in s.scalars(select(TrialRow).where(TrialRow.study_id == study_id, TrialRow.status == PENDING)):
                t.status, t.finished_at = ABANDONED, utcnow()
            s.commit()
            return study

    # -- ask --------------------------------------------------------------------------------

    def _expire_leases(self, s, study: StudyRow) -> None:
        now = utcnow()
        for t in s.scalars(select(TrialRow).where(TrialRow.study_id == study.id, TrialRow.status == PENDING)):
            if t.leased_until is not None and as_utc(t.leased_until) < now:
                t.status, t.finished_at = ABANDONED, now

    def _data_key(self, trials: list[TrialRow]) -> tuple:
        told = tuple(sorted((t.number, t.reward) for t in trials if t.status in (COMPLETED, FAILED)))
        pending = tuple(sorted(t.number for t in trials if t.status == PENDING))
        return (len(trials), told, pending)

    def _suggest(self, study: StudyRow, trials: list[TrialRow], k: int = 1) -> np.ndarray:
        """The next ``k`` points of the study in the unit cube, shape (k, d), distinct and from
        one GP fit; deterministic in (seed, trials), and the first k' rows of any larger k."""
        params = study.parameters
        dim, number = len(params), len(trials)
        initial = _to_unit(params, {p["name"]: p["initial"] for p in params})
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

    def ask(self, study_id: str, client_id: str) -> TrialRow:
        """The client's pending trial (lease renewed), or a new one: :meth:`ask_batch` for one
        robot named like the client."""
        return self.ask_batch(study_id, client_id, [client_id])[0]

    def ask_batch(self, study_id: str, client_id: str, robots: list[str]) -> list[TrialRow]:
        """One trial per robot of ``robots`` (distinct ids, at most MAX_BATCH), in that order:
        the pending trial this client asked for that robot (lease renewed), else a new one; the
        new ones come from one GP fit and differ from each other and from every pending trial.
        All are committed before they are returned, so a retried ask gets the same batch."""
        if not 1 <= len(robots) <= MAX_BATCH:
            raise InvalidInputError("robots", f"one ask is for 1 to {MAX_BATCH} robots, not {len(robots)}")
        if len(set(robots)) != len(robots):
            raise InvalidInputError("robots", "a robot is named twice")
        with self._lock(study_id), self.session() as s:
            study = s.get(StudyRow, study_id)
            if study is None:
                raise NotFoundError("study", study_id)
            if study.state != "open":
                raise ConflictError("study", study_id, study.state, "a closed study takes no more trials")
            self._expire_leases(s, study)
            lease_until = utcnow() + timedelta(seconds=study.lease_s)
            mine = {
                t.robot_id: t
                for t in s.scalars(
                    select(TrialRow).where(
                        TrialRow.study_id == study_id,
                        TrialRow.status == PENDING,
                        TrialRow.client_id == client_id,
                        TrialRow.robot_id.in_(robots),
                    )
                )
            }
            for t in mine.values():
                t.leased_until = lease_until
            new = [r for r in robots if r not in mine]
            if new:
                trials = list(
                    s.scalars(select(TrialRow).where(TrialRow.study_id == study_id).order_by(TrialRow.number))
                )
                key = self._data_key(trials)
                cached = self._cache.get(study_id)
                if cached is not None and cached[0] == key and len(cached[1]) >= len(new):
                    xs = cached[1][: len(new)]
                else:
                    xs = self._suggest(study, trials, len(new))
                for j, (robot, x) in enumerate(zip(new, np.clip(np.asarray(xs, dtype=float), 0.0, 1.0), strict=True)):
                    mine[robot] = TrialRow(
                        study_id=study_id,
                        number=len(trials) + j,
                        theta=_from_unit(study.parameters, x),
                        x=x.tolist(),
                        status=PENDING,
                        client_id=client_id,
                        robot_id=robot,
                        created_at=utcnow(),
                        leased_until=lease_until,
                    )
                    s.add(mine[robot])
                self._batch[study_id] = len(new)
            s.commit()
            batch = [mine[r] for r in robots]
        if new:
            self._mark_dirty(study_id)
        return batch

    # -- tell -------------------------------------------------------------------------------

    def tell(
        self, study_id: str, number: int, reward: float | None, failed: bool, reason: str | None, request_id: str | None
    ) -> TrialRow:
        """Record an episode's reward (or a crash, recorded with the study's failure reward)."""
        with self._lock(study_id), self.session() as s:
            study = s.get(StudyRow, study_id)
            if study is None:
                raise NotFoundError("study", study_id)
            trial = s.scalar(select(TrialRow).where(TrialRow.study_id == study_id, TrialRow.number == number))
            if trial is None:
                raise NotFoundError("trial", f"{study_id}/{number}")
            value = study.failure_reward if failed else float(reward)  # type: ignore[arg-type]
            status = FAILED if failed else COMPLETED
            if trial.status in (COMPLETED, FAILED):
                same = (request_id is not None and request_id == trial.request_id) or (
                    trial.status == status and math.isclose(trial.reward, value, rel_tol=0, abs_tol=0)
                )
                if same:
                    return trial
                raise ConflictError(
                    "trial",
                    f"{study_id}/{number}",
                    trial.status,
                    f"it was told {trial.reward} already; a different value is refused",
                )
            if trial.status == ABANDONED:
                expired_at = as_utc(trial.leased_until or trial.finished_at or utcnow())
                if utcnow() > expired_at + timedelta(seconds=study.grace_s):
                    raise ConflictError(
                        "trial",
                        f"{study_id}/{number}",
                        trial.status,
                        f"its lease expired more than {study.grace_s:g} s ago",
                    )
            trial.status, trial.reward, trial.failure_reason = status, value, reason if failed else None
            trial.request_id, trial.finished_at, trial.leased_until = request_id, utcnow(), None
            self._record_told(s, study, trial)
            s.commit()
        self._mark_dirty(study_id)
        return trial

    @staticmethod
    def _record_told(s, study: StudyRow, trial: TrialRow) -> None:
        """Give a newly told ``trial`` the next place in the told order and replay the study's
        TuRBO state over every told trial in that order (asked and told, or added by hand)."""
        trial.told_seq = (s.scalar(select(func.max(TrialRow.told_seq)).where(TrialRow.study_id == study.id)) or 0) + 1
        s.add(trial)
        s.flush()
        told = list(
            s.scalars(
                select(TrialRow)
                .where(TrialRow.study_id == study.id, TrialRow.status.in_([COMPLETED, FAILED]))
                .order_by(TrialRow.told_seq)
            )
        )
        study.turbo_state = replay([t.reward for t in told], len(study.parameters), turbo_settings(study)).to_json()

    # -- background -------------------------------------------------------------------------

    def _mark_dirty(self, study_id: str) -> None:
        with self._work:
            self._dirty.add(study_id)
            self._work.notify_all()

    def _precompute_loop(self) -> None:
        while True:
            with self._work:
                while not self._dirty and not self._stop:
                    self._work.wait()
                if self._stop:
                    return
                study_id = self._dirty.pop()
            try:
                self.precompute(study_id)
            except Exception:
                log.exception("precomputing the next suggestion of study %s failed", study_id)

    def precompute(self, study_id: str) -> None:
        """Compute and cache the suggestion the next new client will get."""
        study = self.get_study(study_id)
        if study.state != "open":
            return
        trials = self.trials(study_id)
        key = self._data_key(trials)
        cached = self._cache.get(study_id)
        if cached is not None and cached[0] == key and len(cached[1]) >= self._batch.get(study_id, 1):
            return
        self._cache[study_id] = (key, self._suggest(study, trials, self._batch.get(study_id, 1)))

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """True once no precomputation is queued (tests and benchmarks)."""
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._work:
                if not self._dirty:
                    return True
            time.sleep(0.01)
        return False

    # -- trials told by hand ----------------------------------------------------------------

    def add_trial(
        self,
        study_id: str,
        theta: dict[str, float],
        reward: float | None,
        failed: bool,
        reason: str | None,
        client_id: str,
        request_id: str | None,
    ) -> tuple[TrialRow, bool]:
        """Record a θ run outside ask/tell, with its reward (or a crash, recorded with the study's
        failure reward), as a told trial that TuRBO's replay counts like an asked one; returns
        (trial, created). A repeat of ``request_id`` returns the first trial. θ names every tuned
        parameter within its bounds (else InvalidInputError); a closed study takes none (ConflictError)."""
        with self._lock(study_id), self.session() as s:
            study = s.get(StudyRow, study_id)
            if study is None:
                raise NotFoundError("study", study_id)
            if request_id is not None:
                first = s.scalar(
                    select(TrialRow).where(TrialRow.study_id == study_id, TrialRow.request_id == request_id)
                )
                if first is not None:
                    return first, False
            if study.state != "open":
                raise ConflictError("study", study_id, study.state, "a closed study takes no more trials")
            params = {p["name"]: p for p in study.parameters}
            for name, value in theta.items():
                if name not in params:
                    raise InvalidInputError(
                        f"theta.{name}", f"not a tuned parameter; the study tunes {', '.join(params)}"
                    )
                lower, upper = params[name]["lower"], params[name]["upper"]
                if not (math.isfinite(value) and lower <= value <= upper):
                    raise InvalidInputError(f"theta.{name}", f"{value:g} is outside the bounds [{lower:g}, {upper:g}]")
            missing = [name for name in params if name not in theta]
            if missing:
                raise InvalidInputError("theta", f"every tuned parameter is needed; missing {', '.join(missing)}")
            now = utcnow()
            trial = TrialRow(
                study_id=study_id,
                number=s.scalar(select(func.count()).select_from(TrialRow).where(TrialRow.study_id == study_id)) or 0,
                theta={name: float(theta[name]) for name in params},
                x=_to_unit(study.parameters, theta).tolist(),
                status=FAILED if failed else COMPLETED,
                reward=study.failure_reward if failed else float(reward),  # type: ignore[arg-type]
                failure_reason=reason if failed else None,
                client_id=client_id,
                robot_id=client_id,
                request_id=request_id,
                created_at=now,
                finished_at=now,
                leased_until=None,
            )
            self._record_told(s, study, trial)
            s.commit()
        self._mark_dirty(study_id)
        return trial, True
