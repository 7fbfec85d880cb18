"""Training as a service: durable training records, a runner that executes them as Ray tasks
off the API process, progress through a file beside the model, model versions in SQL.

A training whose process dies (an API restart, a lost worker) is queued again at the next start
and re-run from the start: training is deterministic for a seed, so the re-run yields the same
model."""

from __future__ import annotations

import json
import logging
import os
import uuid
from collections.abc import Sequence
from pathlib import Path

import ray
from ray.exceptions import RayError, RayTaskError, TaskCancelledError
from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError, InterfaceError, OperationalError
from sqlalchemy.orm import Session

from services.background import BackgroundLoop
from services.idempotency import create_once, request_hash
from services.job_store import JobStore
from services.models import (
    JobRow,
    JobState,
    ModelRow,
    ShardRow,
    ShardState,
    TrainingRow,
    TrainingState,
    get_or_not_found,
    next_seq,
    utcnow,
)
from workers.errors import ConflictError, InvalidInputError
from workers.model_card import load_model_card
from workers.systems import get_system
from workers.training import TrainingSettings
from workers.training.train import check_init_networks

log = logging.getLogger("paampc.training")


def _progress_path(out_dir: Path) -> Path:
    return out_dir / "progress.json"


def run_training(
    dataset_dirs: list[str], settings: TrainingSettings, out_dir: str, init_model: str | None = None
) -> dict:
    """Body of the training task: train on the datasets together (from the model.json
    ``init_model``, or from scratch), validate in closed loop, write the artifacts
    (:func:`services.model_store.train_validate_save`), reporting each epoch beside the model."""
    from services.model_store import train_validate_save
    from services.training_data import load_training_data

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = load_training_data([Path(d) for d in dataset_dirs])
    progress = _progress_path(out)

    def report(rec: dict) -> None:
        # a whole file for readers, but no fsync: a progress line lost in a crash is rewritten next epoch
        tmp = progress.with_suffix(".tmp")
        tmp.write_text(json.dumps({**rec, "n_samples": len(data.states)}))
        os.replace(tmp, progress)

    init = None if init_model is None else Path(init_model)
    card, _ = train_validate_save(data, settings, out, on_epoch=report, init_model=init)
    return {
        "metrics": dict(card.metrics),
        "validation": card.validation,
        "system": card.system,
        "shards_used": data.n_shards,
    }


training_task = ray.remote(num_cpus=1, max_retries=0)(run_training)


class TrainingStore:
    """Trainings and models in the job store's database."""

    def __init__(self, jobs: JobStore) -> None:
        self.jobs = jobs
        self.session = jobs.session

    def create(
        self,
        dataset_id: str,
        settings: TrainingSettings,
        follow: bool,
        models_root: Path,
        key: str | None,
        also_dataset_ids: Sequence[str] = (),
        init_model_id: str | None = None,
    ) -> tuple[TrainingRow, bool]:
        """Queue a training with ``settings`` on a dataset with a finished shard, together with
        ``also_dataset_ids`` (each of the same system, with a finished shard; ``follow``: again as
        the first dataset's new shards commit), from the networks of the model ``init_model_id`` (of
        the same system) or from scratch; returns (training, created). A repeat of an
        idempotency ``key`` returns the first training (see create_once)."""
        also = list(dict.fromkeys(also_dataset_ids))
        request = {
            "dataset_id": dataset_id,
            **settings.model_dump(mode="json"),
            "follow": follow,
            "also_dataset_ids": also,
            "init_model_id": init_model_id,
        }
        digest = request_hash(request)

        def build(s: Session) -> TrainingRow:
            job = self._trainable(s, dataset_id, "dataset_id")
            for other in also:
                if self._trainable(s, other, "also_dataset_ids").system != job.system:
                    raise InvalidInputError("also_dataset_ids", f"{other} is not a {job.system} dataset")
            if init_model_id is not None:
                init = get_or_not_found(s, ModelRow, init_model_id, "model")
                if init.system != job.system:
                    why = f"{init_model_id} is a {init.system} model, not {job.system}"
                    raise InvalidInputError("init_model_id", why)
                # refused here, not as a failed training: the networks must match the settings'
                check_init_networks(
                    load_model_card(init.path, field="init_model_id"),
                    settings.for_system(get_system(job.system)),
                    "init_model_id",
                )
            tid = uuid.uuid4().hex[:16]
            row = TrainingRow(
                id=tid,
                dataset_id=job.id,
                # the request with the system's networks filled in: what is trained
                options={**request, **settings.for_system(get_system(job.system)).model_dump(mode="json")},
                state=TrainingState.QUEUED.value,
                attempts=0,
                output_dir=str(models_root / tid),
                idempotency_key=key,
                request_hash=digest,
                cancel_requested=False,
                created_at=utcnow(),
                seq=next_seq(s, TrainingRow),
            )
            s.add(row)
            return row

        return create_once(self.session, TrainingRow, "training", key, digest, build)

    @staticmethod
    def _trainable(s: Session, dataset_id: str, field: str) -> JobRow:
        """The job of a dataset with at least one finished shard (else NotFoundError or ConflictError)."""
        job = get_or_not_found(s, JobRow, dataset_id, "dataset")
        done = s.scalar(
            select(func.count()).where(ShardRow.job_id == job.id, ShardRow.state == ShardState.SUCCEEDED.value)
        )
        if not done:
            raise ConflictError("dataset", job.id, job.state, f"{field}: it has no finished shard to train on yet")
        return job

    def get(self, training_id: str) -> TrainingRow:
        with self.session() as s:
            return get_or_not_found(s, TrainingRow, training_id, "training")

    def list(self, limit: int = 50, offset: int = 0) -> tuple[list[TrainingRow], int]:
        with self.session() as s:
            rows = list(s.scalars(select(TrainingRow).order_by(TrainingRow.seq.desc()).limit(limit).offset(offset)))
            return rows, int(s.scalar(select(func.count()).select_from(TrainingRow)) or 0)

    def progress(self, row: TrainingRow) -> dict | None:
        path = _progress_path(Path(row.output_dir))
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    def request_cancel(self, training_id: str) -> TrainingRow:
        with self.session() as s:
            row = get_or_not_found(s, TrainingRow, training_id, "training")
            if TrainingState(row.state).finished:
                raise ConflictError("training", training_id, row.state, "a finished training cannot be cancelled")
            row.cancel_requested = True
            if row.state == TrainingState.QUEUED.value:
                row.state = TrainingState.CANCELLED.value
                row.finished_at = utcnow()
            s.commit()
            return row

    def _set(self, training_id: str, **values) -> None:
        with self.session() as s:
            s.execute(update(TrainingRow).where(TrainingRow.id == training_id).values(**values))
            s.commit()

    def next_queued(self) -> TrainingRow | None:
        """The oldest queued training with something to do. A following training that has used
        every committed shard waits; once its job has finished, it is complete."""
        with self.session() as s:
            rows = list(
                s.scalars(
                    select(TrainingRow).where(TrainingRow.state == TrainingState.QUEUED.value).order_by(TrainingRow.seq)
                )
            )
        for row in rows:
            if row.rounds == 0:
                return row
            job = self.jobs.get_job(row.dataset_id)
            committed = self.jobs.progress(job).shards_done
            if committed > row.shards_used:
                return row
            if JobState(job.state).finished:
                self._set(row.id, state=TrainingState.SUCCEEDED.value, finished_at=utcnow())
        return None

    def claim(self, row: TrainingRow) -> bool:
        """Mark a queued training running, atomically: False when it is no longer queued."""
        with self.session() as s:
            res = s.execute(
                update(TrainingRow)
                .where(TrainingRow.id == row.id, TrainingRow.state == TrainingState.QUEUED.value)
                .values(
                    state=TrainingState.RUNNING.value, attempts=row.attempts + 1, started_at=row.started_at or utcnow()
                )
            )
            s.commit()
            return res.rowcount == 1

    def requeue_running(self) -> int:
        with self.session() as s:
            res = s.execute(
                update(TrainingRow)
                .where(TrainingRow.state == TrainingState.RUNNING.value)
                .values(state=TrainingState.QUEUED.value)
            )
            s.commit()
            return res.rowcount or 0

    @staticmethod
    def round_dir(row: TrainingRow, round_no: int) -> str:
        """Model directory of a round: the training's own for the first, a subdirectory after."""
        return row.output_dir if round_no == 1 else str(Path(row.output_dir) / f"round-{round_no}")

    def finish(self, row: TrainingRow, result: dict, round_no: int) -> ModelRow:
        """Register the round's model version; a following training goes back to the queue to
        wait for more shards, any other one has succeeded."""
        model_id = row.id if round_no == 1 else f"{row.id}-{round_no}"
        follow = bool(row.options.get("follow"))
        with self.session() as s:
            model = ModelRow(
                id=model_id,
                training_id=row.id,
                dataset_id=row.dataset_id,
                system=result["system"],
                path=self.round_dir(row, round_no),
                metrics=result["metrics"],
                validation=result["validation"],
                created_at=utcnow(),
            )
            s.add(model)
            values = {"model_id": model_id, "rounds": round_no, "shards_used": result["shards_used"]}
            if follow:
                values["state"] = TrainingState.QUEUED.value
            else:
                values.update(state=TrainingState.SUCCEEDED.value, finished_at=utcnow())
            s.execute(update(TrainingRow).where(TrainingRow.id == row.id).values(**values))
            s.commit()
            return model

    def get_model(self, model_id: str) -> ModelRow:
        with self.session() as s:
            row = get_or_not_found(s, ModelRow, model_id, "model")
            return row

    def register_shipped(self, directory: Path) -> ModelRow:
        """Register (or refresh) the model shipped in ``directory`` as ``shipped-<name>``: read-only,
        no training, its metrics and validation from its card. Repeats and racing service
        processes leave one row."""
        card = load_model_card(directory)
        values = {
            "system": card.system,
            "path": str(directory.resolve()),
            "metrics": dict(card.metrics),
            "validation": None if card.validation is None else dict(card.validation),
            "shipped": True,
        }
        model_id = f"shipped-{directory.name}"
        with self.session() as s:
            row = s.get(ModelRow, model_id)
            if row is None:
                s.add(ModelRow(id=model_id, training_id=None, dataset_id=None, created_at=utcnow(), **values))
            else:
                for key, value in values.items():
                    setattr(row, key, value)
            try:
                s.commit()
            except IntegrityError:  # another service process registered it first: the same row
                s.rollback()
        return self.get_model(model_id)

    def list_models(self, limit: int = 50, offset: int = 0) -> tuple[list[ModelRow], int]:
        with self.session() as s:
            rows = list(s.scalars(select(ModelRow).order_by(ModelRow.created_at.desc()).limit(limit).offset(offset)))
            return rows, int(s.scalar(select(func.count()).select_from(ModelRow)) or 0)


class TrainingRunner:
    """Runs queued trainings as Ray tasks, up to ``slots`` at once (the API process only waits):
    a campaign's k seeds train side by side where the cluster has the CPUs."""

    def __init__(self, store: TrainingStore, max_attempts: int = 2, poll_s: float = 0.5, slots: int = 1) -> None:
        self.store = store
        self.max_attempts = max_attempts
        self.poll_s = poll_s
        self.slots = slots
        self._loop = BackgroundLoop("training", self.step, log)
        self._running: dict[str, ray.ObjectRef] = {}
        """Training id → its task, for the trainings this runner started."""

    def start(self) -> None:
        """Start running trainings (again, after a :meth:`stop`)."""
        n = self.store.requeue_running()
        if n:
            log.info("resuming: %d trainings that were running are queued again", n)
        self._loop.start()

    def stop(self) -> None:
        self._loop.stop()
        for ref in self._running.values():
            ray.cancel(ref, force=True)
        self._running.clear()
        self.store.requeue_running()

    def step(self) -> None:
        if len(self._running) < self.slots:
            row = self.store.next_queued()
            if row is not None:
                datasets = [row.dataset_id, *row.options.get("also_dataset_ids", [])]
                uris = [self.store.jobs.get_job(d).dataset_uri for d in datasets]
                if self.store.claim(row):  # else another runner took it first
                    settings = TrainingSettings.from_record(row.options)
                    init_id = row.options.get("init_model_id")
                    init = None if init_id is None else self.store.get_model(init_id).path
                    self._running[row.id] = training_task.remote(
                        uris, settings, self.store.round_dir(row, row.rounds + 1), init
                    )
                return
        if not self._running:
            self._loop.wait(self.poll_s)
            return
        for tid, ref in list(self._running.items()):
            if self.store.get(tid).cancel_requested:
                ray.cancel(ref, force=True)
                self.store._set(tid, state=TrainingState.CANCELLED.value, finished_at=utcnow())
                del self._running[tid]
        done, _ = (
            ray.wait(list(self._running.values()), num_returns=1, timeout=self.poll_s) if self._running else ([], [])
        )
        for ref in done:
            tid = next(t for t, r in self._running.items() if r == ref)
            try:
                self._record(ref, tid, self.store.get(tid))
            except (OperationalError, InterfaceError):
                # the database does not answer: the task stays running here, and the next step
                # (the loop retries it) records its outcome once it does
                raise
            except BaseException:
                del self._running[tid]
                raise
            del self._running[tid]

    def _record(self, ref: ray.ObjectRef, tid: str, row: TrainingRow) -> None:
        try:
            result = ray.get(ref)
        except TaskCancelledError:
            self.store._set(tid, state=TrainingState.CANCELLED.value, finished_at=utcnow())
        except RayTaskError as exc:
            self.store._set(tid, state=TrainingState.FAILED.value, error=str(exc.cause), finished_at=utcnow())
        except RayError as exc:
            if row.attempts >= self.max_attempts:
                self.store._set(
                    tid,
                    state=TrainingState.FAILED.value,
                    finished_at=utcnow(),
                    error=f"worker lost after {row.attempts} attempts: {type(exc).__name__}",
                )
            else:
                self.store._set(tid, state=TrainingState.QUEUED.value, error=f"worker lost: {type(exc).__name__}")
        else:
            self.store.finish(row, result, row.rounds + 1)
