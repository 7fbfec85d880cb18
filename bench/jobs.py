"""The synthesis service measured in one run: submission latency, the cost of polling a job of
10,000 shards (GET /jobs and GET /jobs/{id}, against a job of 10 shards), throughput through the
service against the bare runner (`paampc synth`'s code path) on the same samples, and the time
from a kill -9 of `paampc serve` to its job running again.

    .venv/bin/python bench/jobs.py [--samples 60] [--submissions 200] [--polls 200] [--only polling]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import numpy as np
import uvicorn

from api.app import create_app
from services.job_store import as_utc
from services.service import ServiceSettings, SynthesisService
from services.synthesis import init_ray, run_synthesis
from workers.job import JobSpec

ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve_in_thread(service: SynthesisService) -> tuple[str, uvicorn.Server]:
    port = _port()
    server = uvicorn.Server(uvicorn.Config(create_app(service=service), port=port, log_level="warning"))
    threading.Thread(target=server.run, daemon=True).start()
    base = f"http://127.0.0.1:{port}"
    while True:
        try:
            httpx.get(f"{base}/api/v1/health", timeout=1)
            return base, server
        except httpx.HTTPError:
            time.sleep(0.1)


def submission_latency(tmp: Path, n: int) -> np.ndarray:
    """Latency of POST /jobs over real HTTP (API + SQLite; no scheduler, so nothing runs)."""
    service = SynthesisService(ServiceSettings(data_dir=tmp / "latency"), start_scheduler=False)
    base, server = _serve_in_thread(service)
    body = {"system": "cartpole", "samples": 1000, "shard_size": 100, "seed": 0}
    times = []
    with httpx.Client() as client:
        for i in range(n):
            t0 = time.perf_counter()
            res = client.post(f"{base}/api/v1/jobs", json={**body, "seed": i})
            times.append(time.perf_counter() - t0)
            assert res.status_code == 201
    server.should_exit = True
    service.close()
    return np.array(times)


def _commit(service: SynthesisService, job_id: str, n: int) -> None:
    """Commit ``n`` shards of ``job_id`` through the store, as the scheduler does."""
    for _ in range(n):
        ((job, sh),) = service.jobs.claim_shards(1, "bench")
        assert job.id == job_id
        counts = {"ok": sh.n_samples, "failed": 0}
        entry = {"n_rows": sh.n_samples, "file": "f.parquet", "size_bytes": 1, "summary": {"status_counts": counts}}
        service.jobs.mark_succeeded(job.id, sh.index, entry)


def polling_latency(tmp: Path, n_shards: int, n: int) -> dict[str, np.ndarray]:
    """Latency over real HTTP of GET /jobs (a page of 50 jobs, one of them of ``n_shards``
    shards, a tenth committed), GET /jobs/{id} of that job, the same with its ETag (304) and
    GET /jobs/{id}/shards (a page of 100). SQLite; no scheduler."""
    service = SynthesisService(ServiceSettings(data_dir=tmp / f"poll-{n_shards}"), start_scheduler=False)
    for seed in range(49):
        service.jobs.create_job(JobSpec("cartpole", 40, shard_size=4, seed=seed), str(service.store_root))
    # priority 1: its shards are claimed before those of the 49 small jobs
    spec = JobSpec("cartpole", n_shards, shard_size=1, seed=99)
    big, _ = service.jobs.create_job(spec, str(service.store_root), priority=1)
    _commit(service, big.id, n_shards // 10)
    base, server = _serve_in_thread(service)
    paths = {
        "GET /jobs": "/api/v1/jobs",
        "GET /jobs/{id}": f"/api/v1/jobs/{big.id}",
        "GET /jobs/{id}/shards": f"/api/v1/jobs/{big.id}/shards?limit=100&offset={n_shards // 2}",
    }
    times: dict[str, list[float]] = {name: [] for name in [*paths, "GET /jobs/{id} (304)"]}
    with httpx.Client(base_url=base) as client:
        tag = client.get(paths["GET /jobs/{id}"]).headers["etag"]
        for _ in range(n):
            for name, path in paths.items():
                t0 = time.perf_counter()
                assert client.get(path).status_code == 200
                times[name].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            assert client.get(paths["GET /jobs/{id}"], headers={"If-None-Match": tag}).status_code == 304
            times["GET /jobs/{id} (304)"].append(time.perf_counter() - t0)
    server.should_exit = True
    service.close()
    return {name: np.array(t) for name, t in times.items()}


def throughput(tmp: Path, samples: int) -> tuple[float, float]:
    """Seconds for the same job through the service and through the bare runner."""
    init_ray(num_cpus=2)
    # warm both workers first so neither measurement pays for process start and OCP build
    run_synthesis("warm", JobSpec("cartpole", 4, shard_size=1, check_fraction=0.0), tmp / "warm", max_in_flight=2)
    spec = JobSpec("cartpole", samples, shard_size=10, seed=11, check_fraction=0.05)
    t0 = time.perf_counter()
    run_synthesis("bare", spec, tmp / "bare", max_in_flight=2)
    bare = time.perf_counter() - t0

    service = SynthesisService(ServiceSettings(data_dir=tmp / "svc", max_in_flight=2))
    base, server = _serve_in_thread(service)
    body = {"system": "cartpole", "samples": samples, "shard_size": 10, "seed": 11, "check_fraction": 0.05}
    t_submit = datetime.now(UTC)
    job_id = httpx.post(f"{base}/api/v1/jobs", json=body).json()["id"]
    while httpx.get(f"{base}/api/v1/jobs/{job_id}").json()["state"] != "succeeded":
        time.sleep(0.5)  # a client watching a job; the finish time comes from the job record below
    job = service.jobs.get_job(job_id)
    through_service = (as_utc(job.finished_at) - t_submit).total_seconds()
    server.should_exit = True
    service.close()
    return through_service, bare


def restart_time(tmp: Path) -> float:
    """Seconds from SIGKILL of `paampc serve` (mid-job) to a shard of that job running again."""
    port = _port()
    base = f"http://127.0.0.1:{port}"
    args = [
        sys.executable,
        "-m",
        "api.cli",
        "serve",
        "--data-dir",
        str(tmp / "restart"),
        "--port",
        str(port),
        "--num-cpus",
        "2",
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def start() -> subprocess.Popen:
        proc = subprocess.Popen(
            args, cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        while True:
            try:
                httpx.get(f"{base}/api/v1/health", timeout=1)
                return proc
            except httpx.HTTPError:
                time.sleep(0.05)

    proc = start()
    body = {"system": "cartpole", "samples": 40, "shard_size": 4, "seed": 0, "check_fraction": 0.0}
    job_id = httpx.post(f"{base}/api/v1/jobs", json=body).json()["id"]
    while httpx.get(f"{base}/api/v1/jobs/{job_id}").json()["progress"]["shards_done"] < 1:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    t_kill = time.perf_counter()
    proc = start()
    while True:
        job = httpx.get(f"{base}/api/v1/jobs/{job_id}").json()
        if job["progress"]["shards_running"] > 0:
            break
        time.sleep(0.02)
    elapsed = time.perf_counter() - t_kill
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=60)
    return elapsed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--submissions", type=int, default=200)
    ap.add_argument("--polls", type=int, default=200, help="requests per polled endpoint")
    ap.add_argument("--only", choices=["polling"], help="run only this part")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        polls = {n: polling_latency(tmp, n, args.polls) for n in (10, 10_000)}
        print("== paampc synthesis service benchmark ==")
        for name, big in polls[10_000].items():
            small = polls[10][name]
            print(
                f"{name:<22} job of 10,000 shards: p50 {np.median(big) * 1e3:.2f} ms, p99 "
                f"{np.percentile(big, 99) * 1e3:.2f} ms (target p50 <= 20 ms: {np.median(big) / 0.020:.2f} of it); "
                f"job of 10 shards p50 {np.median(small) * 1e3:.2f} ms -> ratio {np.median(big) / np.median(small):.2f}"
            )
        if args.only == "polling":
            return
        lat = submission_latency(tmp, args.submissions)
        svc, bare = throughput(tmp, args.samples)
        restart = restart_time(tmp)
    print(
        f"POST /jobs latency over {lat.size} submissions: p50 {np.median(lat) * 1e3:.1f} ms, "
        f"p99 {np.percentile(lat, 99) * 1e3:.1f} ms"
    )
    print(
        f"{args.samples} samples: service {svc:.1f} s, bare runner {bare:.1f} s -> "
        f"throughput ratio {bare / svc:.2f} (target >= 0.95)"
    )
    print(f"kill -9 of paampc serve -> job running again after restart: {restart:.1f} s")


if __name__ == "__main__":
    main()
