"""Synthesis on Ray: shard tasks that solve and commit Parquet shards, and the runner that
dispatches the missing shards of a dataset with a bounded number in flight.

Resuming is the same as starting: the runner reads the manifest and submits only the shards
that are not committed, so a killed run started again with the same arguments finishes the
dataset without recomputing or duplicating anything.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import ray

from services.dataset_store import Dataset, ManifestEntry
from workers.job import JobSpec, ShardSpec
from workers.shard import run_shard


def synthesize_shard(spec: ShardSpec, dataset_root: str) -> dict[str, object]:
    """Body of the Ray task: solve a shard and commit it; returns its manifest entry as JSON,
    or ``{"cancelled": True}`` when the dataset was cancelled mid-shard (nothing is committed)."""
    dataset = Dataset(Path(dataset_root))
    table, summary = run_shard(spec, dataset.is_cancelled)
    if table.num_rows < spec.n_samples:
        return {"cancelled": True, "shard_index": spec.shard_index}
    summary.node_id = ray.get_runtime_context().get_node_id() if ray.is_initialized() else ""
    summary.extra["pid"] = os.getpid()
    entry = dataset.commit_shard(spec.shard_index, table, summary.to_json())
    return entry.__dict__


# Worker deaths are retried by Ray (system failures); application errors are per-sample statuses.
shard_task = ray.remote(num_cpus=1, max_retries=3)(synthesize_shard)
# The service's scheduler counts attempts itself, durably, so its tasks are not retried by Ray.
scheduled_shard_task = ray.remote(num_cpus=1, max_retries=0)(synthesize_shard)


def init_ray(address: str | None = None, num_cpus: int | None = None) -> None:
    """Join ``address`` (or $RAY_ADDRESS), else start a local instance with ``num_cpus``."""
    if ray.is_initialized():
        return
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)


@dataclass
class Progress:
    """Counts of a running synthesis, from committed shards only."""

    samples_total: int
    samples_done: int = 0
    accepted: int = 0
    failed: int = 0
    shards_total: int = 0
    shards_done: int = 0
    started_at: float = 0.0
    samples_at_start: int = 0

    def add(self, entry: ManifestEntry | dict[str, object]) -> None:
        summary = entry.summary if isinstance(entry, ManifestEntry) else entry["summary"]
        counts = summary["status_counts"]  # type: ignore[index]
        self.samples_done += int(summary["n_rows"])  # type: ignore[index]
        self.accepted += int(counts.get("ok", 0))
        self.failed += int(counts.get("failed", 0)) + int(counts.get("infeasible", 0))
        self.shards_done += 1

    @property
    def rate(self) -> float:
        """Samples per second computed in this run."""
        elapsed = time.monotonic() - self.started_at
        return (self.samples_done - self.samples_at_start) / elapsed if elapsed > 0 else 0.0


def run_synthesis(
    job_id: str,
    spec: JobSpec,
    out_dir: Path,
    max_in_flight: int,
    on_progress: Callable[[Progress], None] | None = None,
) -> Progress:
    """Compute every missing shard of job ``job_id`` into ``out_dir`` on the connected Ray cluster."""
    spec.validate()
    dataset = Dataset(out_dir)
    dataset.create_or_verify(job_id, spec)
    committed = dataset.manifest()
    progress = Progress(samples_total=spec.samples, shards_total=spec.n_shards)
    for entry in committed.values():
        progress.add(entry)
    progress.samples_at_start = progress.samples_done
    progress.started_at = time.monotonic()
    pending = [i for i in range(spec.n_shards) if i not in committed]
    in_flight: dict[ray.ObjectRef, int] = {}
    root = str(out_dir.resolve())
    if on_progress:
        on_progress(progress)
    while pending or in_flight:
        while pending and len(in_flight) < max_in_flight:
            index = pending.pop(0)
            in_flight[shard_task.remote(spec.shard(job_id, index), root)] = index
        done, _ = ray.wait(list(in_flight), num_returns=1)
        for ref in done:
            in_flight.pop(ref)
            progress.add(ray.get(ref))
        if on_progress:
            on_progress(progress)
    return progress
