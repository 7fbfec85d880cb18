"""The synthesis service's parts wired together: job store, dataset root, Ray, scheduler."""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq
import ray
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from services.campaigns import CampaignRunner, CampaignStore
from services.dataset_stats import dataset_histograms
from services.dataset_store import Dataset
from services.job_store import JobStore
from services.leader import LeaderElection, instance_id
from services.models import JobRow, ModelRow
from services.scheduler import Scheduler
from services.suggestions import warm_up
from services.synthesis import init_ray
from services.tokens import TokenStore
from services.training_service import TrainingRunner, TrainingStore
from services.tuning import TuningEngine
from workers.errors import InvalidInputError, NotFoundError
from workers.model_card import load_model_card

log = logging.getLogger("paampc.service")


@dataclass(frozen=True)
class ServiceSettings:
    """Where the service keeps its state and which cluster it uses."""

    data_dir: Path = Path("./paampc-data")
    """Root of the embedded defaults: the SQLite file and the dataset store live below it."""
    database_url: str | None = None
    """SQLAlchemy URL of the job store; default ``sqlite:///<data_dir>/paampc.db``."""
    store: str | None = None
    """Root of the Parquet dataset store (a path shared by every Ray node); default
    ``<data_dir>/datasets``."""
    ray_address: str | None = None
    """Ray cluster to join; default $RAY_ADDRESS, else a local instance."""
    num_cpus: int | None = None
    """CPUs of a local Ray instance (ignored when joining a cluster)."""
    max_in_flight: int | None = None
    """Shards running at once; default one per CPU of the cluster."""
    max_attempts: int = 3
    """Attempts per shard before it and its job fail."""
    max_trainings: int = 1
    """Trainings running at once (each a Ray task of one CPU, in its own bounded memory)."""
    shard_timeout_s: float | None = 3600.0
    """An attempt still running after this long is cancelled and retried like a lost worker
    (a hung solve ends sooner, at the system's IPOPT ``max_wall_time``); None: no deadline."""
    lease_poll_s: float = 1.0
    """How often a standby service tries for the leader lease (its takeover time after the
    leader dies), and how often the leader checks that it still holds it [s]."""
    shipped_models: Path | None = None
    """Directory of the models shipped with paampc (one sub-directory with a model.json each),
    registered at start-up as ``shipped-<name>``; default: ``models/`` of this checkout, else
    ``<prefix>/share/paampc/models`` of an installed paampc."""
    run_training: bool = True
    """Run queued trainings in this process; False where a separate ``paampc training-service``
    (one per deployment) consumes them from the same database."""

    @property
    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'paampc.db').resolve()}"

    @property
    def shipped_models_dir(self) -> Path | None:
        if self.shipped_models is not None:
            return self.shipped_models
        for candidate in (Path(__file__).resolve().parents[1] / "models", Path(sys.prefix) / "share/paampc/models"):
            if candidate.is_dir():
                return candidate
        return None

    @property
    def store_root(self) -> Path:
        if self.store is None:
            return (self.data_dir / "datasets").resolve()
        if "://" in self.store and not self.store.startswith("file://"):
            raise InvalidInputError(
                "store", "only local or shared-filesystem paths are supported so far (no object-store URIs)"
            )
        return Path(self.store.removeprefix("file://")).resolve()


class SynthesisService:
    """Job store + scheduler; started once per process."""

    def __init__(self, settings: ServiceSettings, start_scheduler: bool = True) -> None:
        self.settings = settings
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        self.store_root = settings.store_root
        self.store_root.mkdir(parents=True, exist_ok=True)
        self.models_root = (settings.data_dir / "models").resolve()
        self.jobs = JobStore(settings.resolved_database_url)
        self.trainings = TrainingStore(self.jobs)
        self.tuning = TuningEngine(self.jobs)
        self.tokens = TokenStore(self.jobs)
        self.campaigns = CampaignStore(self.jobs, self.trainings)
        shipped = settings.shipped_models_dir
        for directory in sorted(shipped.iterdir()) if shipped is not None else ():
            if (directory / "model.json").is_file():
                model = self.trainings.register_shipped(directory)
                log.info("shipped model %s (%s) from %s", model.id, model.system, directory)
        self.scheduler: Scheduler | None = None
        self.training_runner: TrainingRunner | None = None
        self.leases: list[LeaderElection] = []
        """Dispatch runs only while this process holds the lease of its role (one leader per
        database); every process serves the API."""
        if start_scheduler:
            init_ray(settings.ray_address, num_cpus=settings.num_cpus)
            owner = instance_id()
            self.scheduler = scheduler = Scheduler(
                self.jobs,
                owner,
                settings.max_in_flight,
                settings.max_attempts,
                shard_timeout_s=settings.shard_timeout_s,
            )
            engine, poll = self.jobs.engine, settings.lease_poll_s
            self.leases.append(LeaderElection(engine, "synthesis", scheduler.start, scheduler.stop, poll, owner))
            if settings.run_training:
                self.training_runner = runner = TrainingRunner(self.trainings, slots=settings.max_trainings)
                self.leases.append(LeaderElection(engine, "training", runner.start, runner.stop, poll, owner))
            campaigns = CampaignRunner(self.campaigns, self.store_root, self.models_root)
            self.leases.append(LeaderElection(engine, "campaign", campaigns.start, campaigns.stop, poll, owner))
            for lease in self.leases:
                lease.start()
            # the first TuRBO step's imports (torch, BoTorch: 1.7 s on a loaded machine) happen
            # here, not in the first robots' asks; gc.freeze() after it was measured and gave
            # nothing (no full collection in 150 ready asks either way)
            warm_up()

    @property
    def is_leader(self) -> bool:
        """Whether this process dispatches synthesis (holds the synthesis lease)."""
        return any(lease.is_leader for lease in self.leases if lease.role == "synthesis")

    def readiness(self) -> list[str]:
        """Why this process cannot serve now (empty: ready): the database does not answer, Ray
        is not initialised where this process dispatches, a lease thread died, or this process
        leads synthesis and its scheduler thread is not running."""
        reasons = []
        try:
            with self.jobs.engine.connect() as conn:
                conn.execute(text("SELECT 1"))
        except SQLAlchemyError as exc:
            reasons.append(f"database unreachable: {str(exc.orig if hasattr(exc, 'orig') else exc).splitlines()[0]}")
        if self.scheduler is not None and not ray.is_initialized():
            reasons.append("Ray is not initialised")
        reasons += [f"the {lease.role} lease thread stopped" for lease in self.leases if not lease.alive]
        if self.scheduler is not None and self.is_leader and not self.scheduler.running:
            reasons.append("this process leads synthesis but its scheduler thread is not running")
        return reasons

    def close(self) -> None:
        self.tuning.close()
        for lease in reversed(self.leases):
            lease.stop()  # stops what it runs; the next leader queues its shards again
        self.jobs.engine.dispose()

    def model_of(self, model_id: str, system: str, field: str) -> ModelRow:
        """Model ``model_id`` of this service, which request field ``field`` names for ``system``."""
        model = self.trainings.get_model(model_id)  # NotFoundError → 404
        if model.system != system:
            raise InvalidInputError(field, f"{model_id} is a {model.system} model, not {system}")
        return model

    def policy_model_path(self, model_id: str | None, system: str) -> str | None:
        """The directory of ``model_id``, whose π(s, θ_nom) drives a policy-sampling job; None for None."""
        return None if model_id is None else self.model_of(model_id, system, "policy_model_id").path

    def cancel_job(self, job_id: str) -> JobRow:
        """Record the cancellation, then signal the running shard tasks through the store."""
        job = self.jobs.request_cancel(job_id)
        Dataset(Path(job.dataset_uri)).mark_cancelled()
        return self.jobs.refresh_job_state(job_id)

    # -- datasets ---------------------------------------------------------------------------

    def dataset(self, dataset_id: str) -> tuple[JobRow, Dataset]:
        job = self.jobs.get_job(dataset_id)  # a dataset is named after its job
        return job, Dataset(Path(job.dataset_uri))

    def dataset_summary(self, dataset_id: str) -> dict:
        job, ds = self.dataset(dataset_id)
        entries = ds.manifest()
        counts: dict[str, int] = {}
        for e in entries.values():
            for k, v in e.summary["status_counts"].items():  # type: ignore[union-attr]
                counts[k] = counts.get(k, 0) + int(v)
        schema_fields: list[dict[str, str]] = []
        metadata: dict = {}
        if entries:
            schema = pq.read_schema(ds.shard_path(entries[min(entries)]))
            schema_fields = [{"name": f.name, "type": str(f.type)} for f in schema]
            metadata = json.loads(schema.metadata.get(b"paampc", b"{}"))
        shards = [
            {
                "index": i,
                "file": e.file,
                "uri": ds.shard_path(e).as_uri(),
                "download": f"/api/v1/datasets/{dataset_id}/shards/{i}",
                "rows": e.n_rows,
                "size_bytes": e.size_bytes,
            }
            for i, e in sorted(entries.items())
        ]
        return {
            "id": dataset_id,
            "job_state": job.state,
            "rows": sum(e.n_rows for e in entries.values()),
            "status_counts": counts,
            "shards": shards,
            "arrow_schema": schema_fields,
            "metadata": metadata,
        }

    def dataset_histograms(self, dataset_id: str, bins: int) -> dict:
        _, ds = self.dataset(dataset_id)
        return {"id": dataset_id, **dataset_histograms(ds, bins)}

    def model_history(self, model_id: str) -> list[dict]:
        """Per-epoch train/validation losses of both networks, as stored in the model card."""
        model = self.trainings.get_model(model_id)
        return [dict(record) for record in load_model_card(model.path).history]

    ARTIFACTS = {  # noqa: RUF012 - a constant table
        "json": ("model.json", "application/json"),
        "pytorch": ("weights.pt", "application/octet-stream"),
        "onnx": ("model.onnx", "application/octet-stream"),
        "c-source": ("paampc_policy.c", "text/x-c"),
        "c-header": ("paampc_policy.h", "text/x-c"),
    }

    def model_artifact(self, model_id: str, fmt: str) -> tuple[Path, str]:
        model = self.trainings.get_model(model_id)
        if fmt not in self.ARTIFACTS:
            raise NotFoundError("artifact format", f"{fmt} (available: {', '.join(self.ARTIFACTS)})")
        name, media = self.ARTIFACTS[fmt]
        path = Path(model.path) / name
        if not path.exists():
            raise NotFoundError("artifact", f"{model_id}/{fmt}")
        return path, media

    def shard_file(self, dataset_id: str, index: int) -> Path:
        _, ds = self.dataset(dataset_id)
        entry = ds.manifest().get(index)
        if entry is None:
            raise NotFoundError("shard", f"{dataset_id}/{index}")
        return ds.shard_path(entry)
