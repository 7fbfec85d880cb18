"""Tuning engine: studies and trials in SQL, TuRBO and Sobol suggestions, leases per robot.

All optimiser state is stored with the study and its trials: the TuRBO state advances by one
reward with every tell (in the order trials were told) and is committed with it, so a restart
restores every study exactly. Suggestions are deterministic in (study seed, trial number, data).
One ask may be for several robots: their trials come from one GP fit (batch Thompson sampling)
and each records the robot that runs it.

Ask and tell read the study row and the few trials they touch, never every trial: the study
keeps its counts and best trial, and the next suggestion is precomputed in the background after
every change, keyed by the study's version. Every change bumps that version, so a write based on
a study another serve process changed in between fails (SQLAlchemy's version counter) and is
run again on the new state.
"""

from __future__ import annotations

import logging
import math
import random
import threading
import time
import uuid
from collections.abc import Callable
from datetime import timedelta
from typing import TypeVar

import numpy as np
from sqlalchemy import Row, func, select, update
from sqlalchemy.orm import Session
from sqlalchemy.orm.exc import StaleDataError

from services.idempotency import create_once, request_hash
from services.job_store import JobStore, as_utc
from services.models import StudyRow, TrialRow, get_or_not_found, next_seq, utcnow
from services.suggestions import (
    ABANDONED,
    COMPLETED,
    FAILED,
    PENDING,
    SuggestionCache,
    from_unit,
    to_unit,
    turbo_settings,
)
from workers.errors import ConflictError, InvalidInputError, NotFoundError
from workers.systems import get_system
from workers.turbo import MIN_SOURCE_TRIALS, TurboState, replay, update_state

log = logging.getLogger("paampc.tuning")

MAX_BATCH = 64
"""Most robots one ask may be for (api.schemas.AskIn.q)."""
WRITE_ATTEMPTS = 8
"""How often a change is run again after another process changed the study in between."""
RETRY_BACKOFF_S = 0.005
"""First pause before a change runs again; doubled per attempt and jittered, so that two
processes that keep colliding on one study fall out of step."""
SUGGESTION_WAIT_S = 120.0
"""How long an ask waits for the suggestion being computed for the study as it is, rather
than computing it a second time (one TuRBO step: seconds at 1,000 trials)."""
T = TypeVar("T")


def default_parameters(system_name: str) -> list[dict]:
    """Every MPC parameter, bounded by the paper's range around θ_nom, starting at θ_nom."""
    system = get_system(system_name)
    return [
        {"name": p.name, "lower": p.nominal - p.bound, "upper": p.nominal + p.bound, "initial": p.nominal}
        for p in system.parameters
    ]


class TuningEngine:
    """Ask/tell on durable studies, with the next suggestion precomputed after every change."""

    def __init__(self, jobs: JobStore) -> None:
        self.session = jobs.session
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()
        self.suggestions = SuggestionCache(self._study_and_trials, jobs.session)
        self.precompute, self.wait_idle = self.suggestions.precompute, self.suggestions.wait_idle

    def close(self) -> None:
        self.suggestions.close()

    def _lock(self, study_id: str) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(study_id, threading.Lock())

    def _changing(self, study_id: str, change: Callable[[], T]) -> T:
        """Run ``change`` (a read-modify-write of one study in one transaction, reading the study
        with ``_study(..., for_change=True)``) until it commits on the version it read. The lock orders
        this process's changes of the study, the row lock other processes' (PostgreSQL) or the
        database's write lock (SQLite, see get_or_not_found); the version is the last guard:
        a change that another process made in between makes this one run again."""
        for attempt in range(1, WRITE_ATTEMPTS + 1):
            try:
                with self._lock(study_id):
                    return change()
            except StaleDataError:
                log.info("study %s changed in another process; change run again (attempt %d)", study_id, attempt)
                time.sleep(RETRY_BACKOFF_S * 2 ** (attempt - 1) * random.random())
        raise ConflictError("study", study_id, "busy", f"changed by others {WRITE_ATTEMPTS} times in a row; retry")

    @staticmethod
    def _study(s: Session, study_id: str, for_change: bool = False) -> StudyRow:
        """The study; ``for_change``: locked until the transaction ends (SELECT … FOR UPDATE)."""
        return get_or_not_found(s, StudyRow, study_id, "study", for_update=for_change)

    def _study_and_trials(self, s: Session, study_id: str) -> tuple[StudyRow, list[Row]]:
        return self._study(s, study_id), self._suggestion_trials(s, study_id)

    SUGGESTION_VIEW = (TrialRow.number, TrialRow.status, TrialRow.reward, TrialRow.x, TrialRow.told_seq)
    """The columns a suggestion reads of each trial (services.suggestions.suggest)."""

    def _suggestion_trials(self, s: Session, study_id: str) -> list[Row]:
        """The study's trials by number as read-only rows of :attr:`SUGGESTION_VIEW`: what a
        suggestion needs, without building an ORM object per trial (at 1,000 trials the
        objects cost more than the TuRBO step)."""
        query = select(*self.SUGGESTION_VIEW).where(TrialRow.study_id == study_id).order_by(TrialRow.number)
        return list(s.execute(query))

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
            if spec["strategy"] != "turbo" and (spec.get("settings") or {}).get("max_crashes") is not None:
                raise InvalidInputError(
                    "max_crashes", f"a crash budget steers TuRBO; a {spec['strategy']} study has none"
                )
            sources = spec.get("warm_start") or []
            if sources and spec["strategy"] != "turbo":
                raise InvalidInputError("warm_start", f"a head start steers TuRBO; a {spec['strategy']} study has none")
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
                seq=next_seq(s, StudyRow),
                n_trials=0,
                n_told=0,
                n_failed=0,
                n_abandoned=0,
            )
            study.turbo_state = replay([], len(params), turbo_settings(study)).to_json()
            if sources:
                study.warm_start = self._source_trials(s, study, sources)
            s.add(study)
            return study

        study, created = create_once(self.session, StudyRow, "study", key, digest, build)
        if created:
            self.suggestions.changed(study.id)
        return study, created

    def _source_trials(self, s: Session, study: StudyRow, sources: list[str]) -> dict:
        """The head start of ``study`` from the told trials of the ``sources`` (studies of its
        system that tune at least its parameters): each trial's θ in the study's unit cube (those
        outside its bounds left out) and its reward, a crash at the study's failure reward."""
        xs, ys = [], []
        for source_id in sources:
            source = self._study(s, source_id)  # NotFoundError (404) for an unknown study
            if source.system != study.system:
                raise InvalidInputError("warm_start", f"study {source_id} tunes {source.system}, not {study.system}")
            missing = sorted({p["name"] for p in study.parameters} - {p["name"] for p in source.parameters})
            if missing:
                raise InvalidInputError("warm_start", f"study {source_id} does not tune {', '.join(missing)}")
            told = s.execute(
                select(TrialRow.theta, TrialRow.status, TrialRow.reward).where(
                    TrialRow.study_id == source_id, TrialRow.status.in_((COMPLETED, FAILED))
                )
            )
            for theta, status, reward in told:
                x = to_unit(study.parameters, theta)
                if np.all((x >= 0.0) & (x <= 1.0)):
                    xs.append(x.tolist())
                    ys.append(study.failure_reward if status == FAILED else float(reward))
        if len(xs) < MIN_SOURCE_TRIALS:
            raise InvalidInputError(
                "warm_start",
                f"the sources have {len(xs)} told trials within this study's bounds; "
                f"a head start needs {MIN_SOURCE_TRIALS}",
            )
        return {"studies": list(sources), "x": xs, "y": ys}

    def get_study(self, study_id: str) -> StudyRow:
        with self.session() as s:
            return self._study(s, study_id)

    def list_studies(self, limit: int = 50, offset: int = 0) -> tuple[list[StudyRow], int]:
        """Studies, newest first, and how many there are."""
        with self.session() as s:
            total = s.scalar(select(func.count()).select_from(StudyRow)) or 0
            rows = s.scalars(select(StudyRow).order_by(StudyRow.seq.desc()).limit(limit).offset(offset))
            return list(rows), total

    def trials(self, study_id: str) -> list[TrialRow]:
        with self.session() as s:
            return self._all_trials(s, study_id)

    TRIAL_VIEW = (
        TrialRow.number,
        TrialRow.theta,
        TrialRow.status,
        TrialRow.reward,
        TrialRow.failure_reason,
        TrialRow.client_id,
        TrialRow.robot_id,
        TrialRow.created_at,
        TrialRow.finished_at,
    )
    """The columns a study's page shows of each trial."""

    def trial_view(self, study_id: str) -> list[Row]:
        """The study's trials by number as read-only rows of :attr:`TRIAL_VIEW` (attributes named
        like TrialRow's): half the cost of ORM objects at 1,000 trials."""
        with self.session() as s:
            return list(
                s.execute(select(*self.TRIAL_VIEW).where(TrialRow.study_id == study_id).order_by(TrialRow.number))
            )

    def trial_page(self, study_id: str, limit: int, offset: int) -> tuple[list[Row], int]:
        """``limit`` trials of the study, newest first, after skipping ``offset``, as rows of
        :attr:`TRIAL_VIEW`, and how many trials it has (its counter: nothing else is read)."""
        with self.session() as s:
            total = self._study(s, study_id).n_trials
            page = select(*self.TRIAL_VIEW).where(TrialRow.study_id == study_id).order_by(TrialRow.number.desc())
            return list(s.execute(page.limit(limit).offset(offset))), total

    @staticmethod
    def _all_trials(s: Session, study_id: str) -> list[TrialRow]:
        return list(s.scalars(select(TrialRow).where(TrialRow.study_id == study_id).order_by(TrialRow.number)))

    def close_study(self, study_id: str) -> StudyRow:
        def change() -> StudyRow:
            with self.session() as s:
                study = self._study(s, study_id, for_change=True)
                study.state = "closed"
                for t in s.scalars(select(TrialRow).where(TrialRow.study_id == study_id, TrialRow.status == PENDING)):
                    t.status, t.finished_at = ABANDONED, utcnow()
                    study.n_abandoned += 1
                s.commit()
                return study

        return self._changing(study_id, change)

    # -- ask --------------------------------------------------------------------------------

    @staticmethod
    def _expire_leases(s: Session, study: StudyRow) -> int:
        """Abandon the pending trials whose lease ran out; how many."""
        now, expired = utcnow(), 0
        for t in s.scalars(select(TrialRow).where(TrialRow.study_id == study.id, TrialRow.status == PENDING)):
            if t.leased_until is not None and as_utc(t.leased_until) < now:
                t.status, t.finished_at = ABANDONED, now
                expired += 1
        if expired:
            study.n_abandoned += expired
        return expired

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
        # wait for a suggestion under way before taking any lock or connection (a TuRBO step
        # takes seconds; tells and asks of other studies go on meanwhile)
        self.suggestions.get(self.get_study(study_id), len(robots), wait_s=SUGGESTION_WAIT_S)
        batch, new = self._changing(study_id, lambda: self._ask_once(study_id, client_id, robots))
        if new:
            self.suggestions.changed(study_id, batch=len(new))
        return batch

    def _ask_once(self, study_id: str, client_id: str, robots: list[str]) -> tuple[list[TrialRow], list[str]]:
        with self.session() as s:
            study = self._study(s, study_id, for_change=True)
            if study.state != "open":
                raise ConflictError("study", study_id, study.state, "a closed study takes no more trials")
            expired = self._expire_leases(s, study)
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
                # guarded: the renewal alone leaves the study row (its version) untouched, so a
                # trial another process abandoned meanwhile must not be renewed back to life
                renewal = update(TrialRow).where(TrialRow.id == t.id, TrialRow.status == PENDING)
                if s.execute(renewal.values(leased_until=lease_until)).rowcount != 1:
                    raise StaleDataError(f"trial {t.number} of study {study_id} left pending in another process")
            new = [r for r in robots if r not in mine]
            if new:
                # computed once per version on the bounded pool (an expired lease changed the
                # pending set the version's suggestion was made for: computed for this ask alone)
                trials = lambda: self._suggestion_trials(s, study_id)  # noqa: E731
                xs = self.suggestions.compute(study, trials, len(new), shared=not expired)
                for j, (robot, x) in enumerate(zip(new, np.clip(np.asarray(xs, dtype=float), 0.0, 1.0), strict=True)):
                    mine[robot] = TrialRow(
                        study_id=study_id,
                        number=study.n_trials + j,
                        theta=from_unit(study.parameters, x),
                        x=x.tolist(),
                        status=PENDING,
                        client_id=client_id,
                        robot_id=robot,
                        created_at=utcnow(),
                        leased_until=lease_until,
                    )
                    s.add(mine[robot])
                study.n_trials += len(new)
            s.commit()
            return [mine[r] for r in robots], new

    # -- tell -------------------------------------------------------------------------------

    def tell(
        self, study_id: str, number: int, reward: float | None, failed: bool, reason: str | None, request_id: str | None
    ) -> TrialRow:
        """Record an episode's reward (or a crash, recorded with the study's failure reward)."""
        trial, changed = self._changing(
            study_id, lambda: self._tell_once(study_id, number, reward, failed, reason, request_id)
        )
        if changed:
            self.suggestions.changed(study_id)
        return trial

    def _tell_once(
        self, study_id: str, number: int, reward: float | None, failed: bool, reason: str | None, request_id: str | None
    ) -> tuple[TrialRow, bool]:
        with self.session() as s:
            study = self._study(s, study_id, for_change=True)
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
                    return trial, False
                raise ConflictError(
                    "trial",
                    f"{study_id}/{number}",
                    trial.status,
                    f"it was told {trial.reward} already; a different value is refused",
                )
            if study.state != "open":
                raise ConflictError("study", study_id, study.state, "a closed study takes no more rewards")
            # one rule, whoever else asked meanwhile (an ask abandons expired trials, a tell does
            # not): a trial takes its reward until lease_s + grace_s after its last ask
            expired_at = as_utc(trial.leased_until or trial.finished_at or utcnow())
            if utcnow() > expired_at + timedelta(seconds=study.grace_s):
                raise ConflictError(
                    "trial",
                    f"{study_id}/{number}",
                    trial.status,
                    f"its lease expired more than {study.grace_s:g} s ago",
                )
            if trial.status == ABANDONED:
                study.n_abandoned -= 1
            trial.status, trial.reward, trial.failure_reason = status, value, reason if failed else None
            trial.request_id, trial.finished_at, trial.leased_until = request_id, utcnow(), None
            self._record_told(study, trial)
            s.commit()
            return trial, True

    @staticmethod
    def _record_told(study: StudyRow, trial: TrialRow) -> None:
        """Give a newly told ``trial`` the next place in the told order, count it, and advance
        the study's TuRBO state by its reward (equal to a replay over the told order)."""
        study.n_told += 1
        trial.told_seq = study.n_told
        study.n_failed += trial.status == FAILED
        value = float(trial.reward)  # type: ignore[arg-type]
        best = study.best_reward
        if best is None or value > best or (value == best and trial.number < study.best_number):
            study.best_number, study.best_reward = trial.number, value  # the first trial of equals
        state = TurboState.from_json(study.turbo_state)  # set when the study was made
        study.turbo_state = update_state(state, turbo_settings(study), value).to_json()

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
        trial, created = self._changing(
            study_id, lambda: self._add_once(study_id, theta, reward, failed, reason, client_id, request_id)
        )
        if created:
            self.suggestions.changed(study_id)
        return trial, created

    def _add_once(
        self,
        study_id: str,
        theta: dict[str, float],
        reward: float | None,
        failed: bool,
        reason: str | None,
        client_id: str,
        request_id: str | None,
    ) -> tuple[TrialRow, bool]:
        with self.session() as s:
            study = self._study(s, study_id, for_change=True)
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
                number=study.n_trials,
                theta={name: float(theta[name]) for name in params},
                x=to_unit(study.parameters, theta).tolist(),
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
            study.n_trials += 1
            s.add(trial)
            self._record_told(study, trial)
            s.commit()
            return trial, True
