"""/metrics for Prometheus: jobs and shards by state and committed samples (read from the job
store at each scrape, so every replica reports the same database), the running jobs' rate, and
the latency of every API operation by route (ask and tell included)."""

from __future__ import annotations

import time
from collections.abc import Iterator

from fastapi import FastAPI, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from services.job_store import JobStore
from services.models import JobState


class StoreCollector(Collector):
    """What the job store holds, by aggregate queries at scrape time."""

    def __init__(self, app: FastAPI) -> None:
        self.app = app

    def collect(self) -> Iterator[Metric]:
        store: JobStore = self.app.state.service.jobs
        jobs, shards, samples = store.state_counts()
        by_job = GaugeMetricFamily("paampc_jobs", "synthesis jobs by state", labels=["state"])
        for state in JobState:
            by_job.add_metric([state.value], jobs.get(state.value, 0))
        yield by_job
        by_shard = GaugeMetricFamily("paampc_shards", "shards by state", labels=["state"])
        for state, n in sorted(shards.items()):
            by_shard.add_metric([state], n)
        yield by_shard
        yield CounterMetricFamily("paampc_samples_committed", "samples of committed shards", value=samples)
        running, _ = store.list_jobs(JobState.RUNNING.value, limit=500)
        rate = sum(p.rate for p in store.progress_of(running).values())
        yield GaugeMetricFamily(
            "paampc_samples_per_second", "samples per second of the running jobs together", value=rate
        )


def install_metrics(app: FastAPI) -> None:
    """Serve GET /metrics (outside the API and its auth, as Prometheus scrapes) from a registry
    of this app's own, and time every request by its route template."""
    registry = CollectorRegistry()
    registry.register(StoreCollector(app))
    latency = Histogram(
        "paampc_http_request_duration_seconds",
        "API latency by method, route under /api/v1 and status (ask: POST /studies/{study_id}/ask)",
        ["method", "route", "status"],
        buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
        registry=registry,
    )

    @app.middleware("http")
    async def _time(request: Request, call_next):
        t0 = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        if route is not None and request.url.path.startswith("/api/"):
            latency.labels(request.method, route.path, str(response.status_code)).observe(time.perf_counter() - t0)
        return response

    @app.get("/metrics", include_in_schema=False)
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
