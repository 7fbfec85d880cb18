"""SQL tables of jobs and shards (SQLAlchemy 2 declarative). The schema is created and evolved
by the Alembic migrations in ``services/migrations``, never by ``create_all``."""

from __future__ import annotations

from datetime import UTC, datetime
from enum import StrEnum
from typing import ClassVar, TypeVar

from sqlalchemy import JSON, DateTime, ForeignKey, Integer, String, Text, UniqueConstraint, delete, false, func, select
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, relationship

from workers.errors import NotFoundError
from workers.job import JobSpec


def utcnow() -> datetime:
    return datetime.now(UTC)


class RunState(StrEnum):
    """Life cycle shared by jobs, shards and trainings."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def finished(self) -> bool:
        return self in (RunState.SUCCEEDED, RunState.FAILED, RunState.CANCELLED)


JobState = ShardState = TrainingState = RunState


class Base(DeclarativeBase):
    type_annotation_map: ClassVar[dict] = {datetime: DateTime(timezone=True)}


RowT = TypeVar("RowT", bound=Base)


def get_or_not_found(s: Session, table: type[RowT], key: str, what: str, for_update: bool = False) -> RowT:
    """The row of ``table`` with primary key ``key``, else NotFoundError(``what``, ``key``) (a 404 at
    the API); ``for_update``: locked until the transaction ends (SELECT … FOR UPDATE; on SQLite
    the whole database's write lock)."""
    if for_update and s.get_bind().dialect.name == "sqlite":
        # SQLite has no row lock: a write that touches no row takes the database's write lock,
        # so that the read below is inside the write transaction and no other process's
        # change can come in between (without it, six robots on two engines ran out of retries)
        s.execute(delete(table).where(false()).execution_options(synchronize_session=False))
    row = s.get(table, key, with_for_update=for_update)
    if row is None:
        raise NotFoundError(what, key)
    return row


def next_seq(s: Session, table: type[Base]) -> int:
    """The list position of a new record of ``table`` (its ``seq`` column: newest first in lists)."""
    return (s.scalar(select(func.max(table.seq))) or 0) + 1  # type: ignore[attr-defined]


JOB_SPEC_COLUMNS = (
    "system",
    "samples",
    "shard_size",
    "seed",
    "check_fraction",
    "sampling",
    "rollout_steps",
    "policy_model",
    "warm_start",
    "focus_plants",
    "focus_share",
    "focus_crash_s",
    "whole_task_share",
    "region",
    "options",
)
"""The columns of ``jobs`` that hold a :class:`JobSpec` (the JSON names of its fields)."""


class JobRow(Base):
    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    system: Mapped[str] = mapped_column(String(64))
    samples: Mapped[int] = mapped_column(Integer)
    shard_size: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(Integer)
    check_fraction: Mapped[float]
    sampling: Mapped[str] = mapped_column(String(32))
    rollout_steps: Mapped[int] = mapped_column(Integer)
    policy_model: Mapped[str | None] = mapped_column(Text, nullable=True)
    """policy sampling: path of the driving model's directory."""
    warm_start: Mapped[bool] = mapped_column(default=False, server_default=false())
    focus_plants: Mapped[list] = mapped_column(JSON, default=list, server_default="[]")
    """task sampling: true θ of the plants a share (focus_share) of the episodes run on."""
    focus_share: Mapped[float] = mapped_column(default=0.0, server_default="0")
    focus_crash_s: Mapped[list] = mapped_column(JSON, default=list, server_default="[]")
    """task sampling: per focus plant, when the last model crashed there (null: it did not)."""
    whole_task_share: Mapped[float] = mapped_column(default=0.0, server_default="0")
    region: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    options: Mapped[dict] = mapped_column(JSON, default=dict)
    priority: Mapped[int] = mapped_column(Integer, default=0)
    state: Mapped[str] = mapped_column(String(16), index=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    dataset_uri: Mapped[str] = mapped_column(Text)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True, unique=True)
    request_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(default=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(nullable=True)
    seq: Mapped[int] = mapped_column(Integer, index=True)
    """Submission order (first come first served within a priority)."""

    shards: Mapped[list[ShardRow]] = relationship(back_populates="job", order_by="ShardRow.index")

    @staticmethod
    def spec_columns(spec: JobSpec) -> dict[str, object]:
        """The columns that hold ``spec`` (see :meth:`spec`)."""
        return {
            "system": spec.system,
            "samples": spec.samples,
            "shard_size": spec.shard_size,
            "seed": spec.seed,
            "check_fraction": spec.check_fraction,
            "sampling": spec.sampling,
            "rollout_steps": spec.rollout_steps,
            "policy_model": spec.policy_model,
            "warm_start": spec.warm_start,
            "focus_plants": [list(theta) for theta in spec.focus_plants],
            "focus_share": spec.focus_share,
            "focus_crash_s": list(spec.focus_crash_s),
            "whole_task_share": spec.whole_task_share,
            "region": None if spec.region is None else {"lower": list(spec.region[0]), "upper": list(spec.region[1])},
            "options": dict(spec.solver_options),
        }

    def spec(self) -> JobSpec:
        """What the job computes."""
        return JobSpec.from_json({name: getattr(self, name) for name in JOB_SPEC_COLUMNS})


class ShardRow(Base):
    __tablename__ = "shards"
    __table_args__ = (UniqueConstraint("job_id", "index", name="uq_shard_job_index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    first_sample: Mapped[int] = mapped_column(Integer)
    n_samples: Mapped[int] = mapped_column(Integer)
    state: Mapped[str] = mapped_column(String(16), index=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    n_rows: Mapped[int] = mapped_column(Integer, default=0)
    accepted: Mapped[int] = mapped_column(Integer, default=0)
    failed_samples: Mapped[int] = mapped_column(Integer, default=0)
    status_counts: Mapped[dict] = mapped_column(JSON, default=dict)
    file: Mapped[str | None] = mapped_column(Text, nullable=True)
    size_bytes: Mapped[int] = mapped_column(Integer, default=0)
    node_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    owner: Mapped[str | None] = mapped_column(String(80), nullable=True)
    """The service instance (the leader) that dispatched the current attempt."""
    started_at: Mapped[datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(nullable=True)

    job: Mapped[JobRow] = relationship(back_populates="shards")


class TrainingRow(Base):
    __tablename__ = "trainings"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    dataset_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), index=True)
    options: Mapped[dict] = mapped_column(JSON, default=dict)
    state: Mapped[str] = mapped_column(String(16), index=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    model_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    """The newest model version this training produced."""
    rounds: Mapped[int] = mapped_column(Integer, default=0)
    """Finished training rounds (more than one when following a running job)."""
    shards_used: Mapped[int] = mapped_column(Integer, default=0)
    """Committed shards the newest model was trained on."""
    output_dir: Mapped[str] = mapped_column(Text)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True, unique=True)
    request_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(default=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(nullable=True)
    seq: Mapped[int] = mapped_column(Integer, index=True)


class ModelRow(Base):
    __tablename__ = "models"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    training_id: Mapped[str | None] = mapped_column(ForeignKey("trainings.id"), index=True, nullable=True)
    """None for a shipped model."""
    dataset_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    """None for a shipped model (its datasets are in its card's provenance)."""
    system: Mapped[str] = mapped_column(String(64))
    path: Mapped[str] = mapped_column(Text)
    """Directory holding model.json, weights.pt and the C export."""
    metrics: Mapped[dict] = mapped_column(JSON, default=dict)
    validation: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    shipped: Mapped[bool] = mapped_column(default=False)
    """Shipped with paampc (``models/``): registered at start-up, read-only, no training."""


class StudyRow(Base):
    __tablename__ = "studies"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    system: Mapped[str] = mapped_column(String(64))
    model_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    parameters: Mapped[list] = mapped_column(JSON)
    """[{name, lower, upper, initial}] in θ units; the engine works in the unit cube of these bounds."""
    strategy: Mapped[str] = mapped_column(String(16))
    seed: Mapped[int] = mapped_column(Integer)
    settings: Mapped[dict] = mapped_column(JSON)
    failure_reward: Mapped[float]
    lease_s: Mapped[float]
    grace_s: Mapped[float]
    state: Mapped[str] = mapped_column(String(16))
    turbo_state: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    warm_start: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    """The head start: {"studies": [source ids], "x": [[…]] their told trials in this study's unit
    cube, "y": [rewards]}, copied when the study opened (so the study is rebuilt from its own
    record); None: a cold start."""
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True, unique=True)
    request_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    seq: Mapped[int] = mapped_column(Integer, index=True)
    # The study's state kept incrementally with its trials, so that an ask or a tell reads
    # one study row and the few trials it touches, never every trial.
    version: Mapped[int] = mapped_column(Integer, default=1)
    """Bumped by every change of the study or its trials; an UPDATE that finds another version
    (a second serve process changed the study in between) fails, and the change is retried."""
    n_trials: Mapped[int] = mapped_column(Integer, default=0)
    """Trials created so far: the next trial's number."""
    n_told: Mapped[int] = mapped_column(Integer, default=0)
    """Trials told (a crash counts): the last told_seq."""
    n_failed: Mapped[int] = mapped_column(Integer, default=0)
    n_abandoned: Mapped[int] = mapped_column(Integer, default=0)
    best_number: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """The told trial of highest reward (the first of equals)."""
    best_reward: Mapped[float | None] = mapped_column(nullable=True)

    __mapper_args__: ClassVar[dict] = {"version_id_col": version}


class TrialRow(Base):
    __tablename__ = "trials"
    __table_args__ = (UniqueConstraint("study_id", "number", name="uq_trial_study_number"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    number: Mapped[int] = mapped_column(Integer)
    theta: Mapped[dict] = mapped_column(JSON)
    x: Mapped[list] = mapped_column(JSON)
    """The point in the unit cube."""
    status: Mapped[str] = mapped_column(String(16), index=True)
    """pending | completed | failed | abandoned"""
    reward: Mapped[float | None] = mapped_column(nullable=True)
    """The reward the engine uses: the measured one, or the study's failure reward."""
    failure_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    client_id: Mapped[str] = mapped_column(String(200))
    """Who asked for it (or told it by hand)."""
    robot_id: Mapped[str] = mapped_column(String(256))
    """The robot that runs it: one of the robots of a batch ask, else the client."""
    request_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    told_seq: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """Order in which trials were told (TuRBO's counters replay in this order)."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    leased_until: Mapped[datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(nullable=True)


class TokenRow(Base):
    __tablename__ = "tokens"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    """SHA-256 of the token: the token itself is shown once and never stored."""
    scope: Mapped[str] = mapped_column(String(16))
    """admin | robot"""
    study_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    """The one study a robot token may ask and tell on."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(nullable=True)


class CampaignRow(Base):
    __tablename__ = "campaigns"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    system: Mapped[str] = mapped_column(String(64))
    spec: Mapped[dict] = mapped_column(JSON)
    """{seed, targets, budget, recipe} with every default filled (workers.campaign's settings)."""
    state: Mapped[str] = mapped_column(String(16), index=True)
    """queued | running | succeeded (targets met) | stopped (budget, rounds or no improvement) | failed | cancelled"""
    round: Mapped[int] = mapped_column(Integer, default=0)
    step: Mapped[str] = mapped_column(String(16), default="label")
    """The step of ``round`` to do next: label | train | select | test."""
    rounds: Mapped[list] = mapped_column(JSON, default=list)
    """Per round what it made and measured (jobs, trainings, models, selection and test figures)."""
    best_model_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    stop_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(default=False)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True, unique=True)
    request_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(nullable=True)
    seq: Mapped[int] = mapped_column(Integer, index=True)
