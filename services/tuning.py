"""Tuning engine: studies and trials in SQL, TuRBO and Sobol suggestions, leases per robot.

All optimiser state derives from the stored trials (the TuRBO state is replayed from the told
trials in the order they were told and stored with every transition), so a restart restores
every study exactly. Suggestions are deterministic in (study seed, trial number, data).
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
from workers.turbo import TurboSettings, replay, sobol_suggest, turbo_suggest

log = logging.getLogger("paampc.tuning")

PENDING, COMPLETED, FAILED, ABANDONED = "pending", "completed", "failed", "abandoned"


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
        self._guard = threading.Lock()
        # torch's global RNG drives the Thompson samples: one suggestion at a time keeps them
        # reproducible when the precompute thread and a request compute concurrently
        self._compute = threading.Lock()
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

    def _suggest(self, study: StudyRow, trials: list[TrialRow]) -> np.ndarray:
        params = study.parameters
        dim, number = len(params), len(trials)
        seed = (study.seed * 1_000_003 + number) % (2**31)
        if study.strategy == "sobol":
            if number == 0:
                return _to_unit(params, {p["name"]: p["initial"] for p in params})
            return sobol_suggest(number - 1, dim, study.seed)
        told = sorted((t for t in trials if t.status in (COMPLETED, FAILED)), key=lambda t: t.told_seq or 0)
        if number == 0 or (not told and not any(t.status == PENDING for t in trials)):
            return _to_unit(params, {p["name"]: p["initial"] for p in params})
        settings = turbo_settings(study)
        state = replay([t.reward for t in told], dim, settings)
        x = np.array([t.x for t in told]).reshape(-1, dim)
        y = np.array([t.reward for t in told])
        failed = np.array([t.status == FAILED for t in told], dtype=bool)
        pending = np.array([t.x for t in trials if t.status == PENDING]).reshape(-1, dim)
        if not len(told):  # only pending points: spread around the initial point
            x = _to_unit(params, {p["name"]: p["initial"] for p in params})[None, :]
            y, failed = np.zeros(1), np.zeros(1, dtype=bool)
        return turbo_suggest(x, y, pending, state, settings, seed, failed=failed, design_seed=study.seed)

    def ask(self, study_id: str, client_id: str) -> TrialRow:
        """The client's pending trial (lease renewed), or a new one."""
        with self._lock(study_id), self.session() as s:
            study = s.get(StudyRow, study_id)
            if study is None:
                raise NotFoundError("study", study_id)
            if study.state != "open":
                raise ConflictError("study", study_id, study.state, "a closed study takes no more trials")
            self._expire_leases(s, study)
            lease_until = utcnow() + timedelta(seconds=study.lease_s)
            mine = s.scalar(
                select(TrialRow).where(
                    TrialRow.study_id == study_id, TrialRow.status == PENDING, TrialRow.client_id == client_id
                )
            )
            if mine is not None:
                mine.leased_until = lease_until
                s.commit()
                return mine
            trials = list(s.scalars(select(TrialRow).where(TrialRow.study_id == study_id).order_by(TrialRow.number)))
            key = self._data_key(trials)
            cached = self._cache.get(study_id)
            if cached is not None and cached[0] == key:
                x = cached[1]
            else:
                with self._compute:
                    x = self._suggest(study, trials)
            x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
            trial = TrialRow(
                study_id=study_id,
                number=len(trials),
                theta=_from_unit(study.parameters, x),
                x=x.tolist(),
                status=PENDING,
                client_id=client_id,
                created_at=utcnow(),
                leased_until=lease_until,
            )
            s.add(trial)
            s.commit()
        self._mark_dirty(study_id)
        return trial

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
        if cached is not None and cached[0] == key:
            return
        with self._compute:
            x = self._suggest(study, trials)
        self._cache[study_id] = (key, x)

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
                request_id=request_id,
                created_at=now,
                finished_at=now,
                leased_until=None,
            )
            self._record_told(s, study, trial)
            s.commit()
        self._mark_dirty(study_id)
        return trial, True
