"""The synthesis service measured in one run: submission latency, throughput through the
service against the bare runner (`paampc synth`'s code path) on the same samples, and the
time from a kill -9 of `paampc serve` to its job running again.

    .venv/bin/python bench/jobs.py [--samples 60] [--submissions 200]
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
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        lat = submission_latency(tmp, args.submissions)
        svc, bare = throughput(tmp, args.samples)
        restart = restart_time(tmp)
    print("== paampc synthesis service benchmark ==")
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
