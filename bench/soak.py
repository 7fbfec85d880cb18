"""A soak of one `paampc serve` (issue 25): a TuRBO study with 8 robots, synthesis jobs and
trainings, all over real HTTP on loopback, for --minutes (default 20).

The service runs as a subprocess (its own process group, local Ray with --num-cpus). Threads
drive it as its users would:

- ``--robots`` robots (default 8), each: ask → an episode of ``--episode-s`` seconds (a sleep; the
  reward a smooth function of θ, now and then a crash) → tell, honouring Retry-After on a 503;
- a pipeline: a synthesis job (``--samples`` in shards of ``--shard-size``), once it succeeds a
  training on it, once that finishes the next job, until the end;
- a dashboard: every few seconds GET /studies/{id}, /jobs, /trainings, the job and the training
  it follows, /health/ready and /metrics.

Every ``--sample-s`` seconds it samples the service: the RSS of the serve process (and of its
whole process tree, Ray included), its open file descriptors, and its database connections
(SQLite: descriptors open on the database files; PostgreSQL: rows of pg_stat_activity for the
database). It prints RSS over time, the p50/p99 latency of each endpoint, the 5xx count, and
checks the targets: RSS flat within 10 % after warm-up (the first quarter, at most 2 minutes),
no growth of descriptors or connections, no 5xx. ``--json PATH`` writes every figure.

    .venv/bin/python bench/soak.py                     # 20 minutes, SQLite
    .venv/bin/python bench/soak.py --minutes 2         # a short check
    .venv/bin/python bench/soak.py --database-url postgresql+psycopg://postgres@127.0.0.1:5432/soak

A PostgreSQL database named by --database-url must exist (it may be empty). Exits 1 when a
target is missed, 2 when the service did not come up.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.helpers import free_port, serve, wait_up  # noqa: E402 - the tests' way to start `paampc serve`

PARAMETERS = [
    {"name": "M", "lower": 0.3, "upper": 0.7, "initial": 0.5},
    {"name": "m_add", "lower": 0.0, "upper": 0.2, "initial": 0.1},
    {"name": "C2", "lower": 0.5, "upper": 2.0, "initial": 1.0},
]
TRAINING = {
    "action_hidden": [16, 16],
    "sensitivity_hidden": [16, 16],
    "epochs": 10,
    "batch_size": 32,
    "validation_instances": 0,
}
TEMPLATES = [
    (re.compile(r"^/api/v1/studies/[^/]+/trials/\d+/tell$"), "/api/v1/studies/{id}/trials/{n}/tell"),
    (re.compile(r"^/api/v1/studies/[^/]+/ask$"), "/api/v1/studies/{id}/ask"),
    (re.compile(r"^/api/v1/studies/[^/]+$"), "/api/v1/studies/{id}"),
    (re.compile(r"^/api/v1/jobs/[^/]+$"), "/api/v1/jobs/{id}"),
    (re.compile(r"^/api/v1/trainings/[^/]+$"), "/api/v1/trainings/{id}"),
]


def endpoint(method: str, path: str) -> str:
    for pattern, template in TEMPLATES:
        if pattern.match(path):
            return f"{method} {template}"
    return f"{method} {path}"


class Recorder:
    """Latency and status of every request, by endpoint (thread-safe)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latency: dict[str, list[float]] = defaultdict(list)
        self.status: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.server_errors: list[str] = []

    def request(self, http: httpx.Client, method: str, path: str, **kwargs) -> httpx.Response | None:
        key = endpoint(method, path)
        start = time.perf_counter()
        try:
            res = http.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            with self.lock:
                self.status[key][type(exc).__name__] += 1
            return None
        elapsed = time.perf_counter() - start
        with self.lock:
            self.latency[key].append(elapsed)
            self.status[key][str(res.status_code)] += 1
            if res.status_code >= 500:
                self.server_errors.append(f"{key} {res.status_code} {res.text[:200]}")
        return res


# -- the service's process --------------------------------------------------------------------------


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = defaultdict(list)
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children[ppid].append(int(proc.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def open_fds(pid: int) -> list[str]:
    targets = []
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            targets.append(os.readlink(fd))
        except OSError:
            continue
    return targets


class Sampler:
    """RSS, descriptors and database connections of the service, every ``every_s``."""

    def __init__(self, pid: int, database_url: str, db_file: Path | None, every_s: float) -> None:
        self.pid, self.database_url, self.db_file, self.every_s = pid, database_url, db_file, every_s
        self.samples: list[dict] = []
        self._engine = None
        if database_url.startswith("postgresql"):
            from sqlalchemy import create_engine
            from sqlalchemy.pool import NullPool

            self._engine = create_engine(database_url, poolclass=NullPool)

    def db_connections(self, fds: list[str]) -> int:
        if self._engine is None:  # SQLite: each connection holds the database file open once
            return sum(1 for target in fds if target == str(self.db_file))
        from sqlalchemy import text

        with self._engine.connect() as conn:
            # the sampler's own connection excluded
            q = "SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() AND pid <> pg_backend_pid()"
            return int(conn.execute(text(q)).scalar() or 0)

    def sample(self, t: float) -> dict:
        fds = open_fds(self.pid)
        tree = 0
        for p in descendants(self.pid):
            try:
                tree += rss_kb(p)
            except OSError:
                continue
        row = {
            "t_s": round(t, 1),
            "rss_mb": round(rss_kb(self.pid) / 1024, 1),
            "tree_rss_mb": round(tree / 1024, 1),
            "fds": len(fds),
            "db_connections": self.db_connections(fds),
        }
        self.samples.append(row)
        return row

    def close(self) -> None:
        if self._engine is not None:
            self._engine.dispose()


# -- the users --------------------------------------------------------------------------------------


def reward_of(theta: dict[str, float]) -> float:
    return -((theta["M"] - 0.55) ** 2) / 0.05 - ((theta["C2"] - 1.4) ** 2) / 0.5 - (theta["m_add"] - 0.05) ** 2


def wait_retry_after(res: httpx.Response, stop: threading.Event) -> None:
    try:
        delay = float(res.headers.get("Retry-After", "1"))
    except ValueError:
        delay = 1.0
    stop.wait(min(max(delay, 0.1), 10.0))


def robot(rec: Recorder, base: str, sid: str, name: str, episode_s: float, stop: threading.Event, counts: dict):
    rnd = random.Random(name)
    with httpx.Client(base_url=base, timeout=60) as http:
        while not stop.is_set():
            res = rec.request(http, "POST", f"/api/v1/studies/{sid}/ask", json={"client_id": name})
            if res is None or res.status_code != 200:
                if res is not None and res.status_code == 503:
                    wait_retry_after(res, stop)
                else:
                    stop.wait(1.0)
                continue
            trial = res.json()
            stop.wait(episode_s * rnd.uniform(0.5, 1.5))  # the episode
            if rnd.random() < 0.05:
                body = {"failed": True, "reason": "fell over", "request_id": f"{name}-{trial['trial_id']}"}
            else:
                body = {"reward": reward_of(trial["theta"]), "request_id": f"{name}-{trial['trial_id']}"}
            path = f"/api/v1/studies/{sid}/trials/{trial['trial_id']}/tell"
            for _ in range(5):  # a tell is retried with its request_id: a repeat is a no-op
                told = rec.request(http, "POST", path, json=body)
                if told is not None and told.status_code < 500:
                    break
                if told is not None:
                    wait_retry_after(told, stop)
            counts[name] = counts.get(name, 0) + 1


def pipeline(rec: Recorder, base: str, args: argparse.Namespace, stop: threading.Event, state: dict) -> None:
    """Job → training on it → next job, until the end; ``state`` names the current ones."""
    seed = 0
    with httpx.Client(base_url=base, timeout=60) as http:
        while not stop.is_set():
            seed += 1
            body = {
                "system": "cartpole",
                "samples": args.samples,
                "shard_size": args.shard_size,
                "seed": seed,
                "check_fraction": 0.0,
            }
            res = rec.request(http, "POST", "/api/v1/jobs", json=body)
            if res is None or res.status_code != 201:
                stop.wait(2.0)
                continue
            state["job"] = job_id = res.json()["id"]
            job_state = None
            while not stop.is_set():
                got = rec.request(http, "GET", f"/api/v1/jobs/{job_id}")
                job_state = got.json()["state"] if got is not None and got.status_code == 200 else None
                if job_state in ("succeeded", "failed", "cancelled"):
                    break
                stop.wait(1.0)
            state.setdefault("jobs", []).append((job_id, job_state))
            if job_state != "succeeded":
                continue
            res = rec.request(http, "POST", "/api/v1/trainings", json={"dataset_id": job_id, **TRAINING})
            if res is None or res.status_code != 201:
                continue
            state["training"] = tid = res.json()["id"]
            training_state = None
            while not stop.is_set():
                got = rec.request(http, "GET", f"/api/v1/trainings/{tid}")
                training_state = got.json()["state"] if got is not None and got.status_code == 200 else None
                if training_state in ("succeeded", "failed", "cancelled"):
                    break
                stop.wait(1.0)
            state.setdefault("trainings", []).append((tid, training_state))


def dashboard(rec: Recorder, base: str, sid: str, stop: threading.Event, state: dict) -> None:
    with httpx.Client(base_url=base, timeout=60) as http:
        while not stop.wait(3.0):
            rec.request(http, "GET", f"/api/v1/studies/{sid}")
            rec.request(http, "GET", "/api/v1/jobs")
            rec.request(http, "GET", "/api/v1/trainings")
            if "job" in state:
                rec.request(http, "GET", f"/api/v1/jobs/{state['job']}")
            if "training" in state:
                rec.request(http, "GET", f"/api/v1/trainings/{state['training']}")
            rec.request(http, "GET", "/api/v1/health/ready")
            rec.request(http, "GET", "/metrics")


# -- the run ----------------------------------------------------------------------------------------


def stop_serve(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else math.nan


def verdict(samples: list[dict], warmup_s: float) -> dict:
    """The targets over the samples after warm-up: RSS within 10 % of its first value after
    warm-up (its largest deviation), descriptors and connections no higher at the end than
    their highest during the first half after warm-up (no trend, allowing their jitter)."""
    after = [s for s in samples if s["t_s"] >= warmup_s]
    if len(after) < 3:
        return {"enough_samples": False}
    base = after[0]["rss_mb"]
    worst = max(abs(s["rss_mb"] - base) / base for s in after)
    half = after[: max(1, len(after) // 2)]
    tail = after[-max(1, len(after) // 4) :]
    fds_growth = max(s["fds"] for s in tail) - max(s["fds"] for s in half)
    conn_growth = max(s["db_connections"] for s in tail) - max(s["db_connections"] for s in half)
    return {
        "enough_samples": True,
        "rss_after_warmup_mb": base,
        "rss_end_mb": after[-1]["rss_mb"],
        "rss_max_deviation": round(worst, 4),
        "rss_flat_within_10pct": worst <= 0.10,
        "fds_growth": fds_growth,
        "db_connections_growth": conn_growth,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=20.0, help="how long the load runs (default 20)")
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--episode-s", type=float, default=2.0, help="mean episode length of a robot [s]")
    parser.add_argument("--samples", type=int, default=48, help="samples of each synthesis job")
    parser.add_argument("--shard-size", type=int, default=8)
    parser.add_argument("--num-cpus", type=int, default=2, help="CPUs of the service's local Ray")
    parser.add_argument("--sample-s", type=float, default=10.0, help="seconds between samples of the service")
    parser.add_argument("--database-url", help="default: SQLite in the data directory")
    parser.add_argument("--data-dir", type=Path, help="default: a new temporary directory, removed after")
    parser.add_argument("--access-log", action="store_true", help="keep serve's log line per request")
    parser.add_argument("--json", type=Path, help="write every figure here")
    args = parser.parse_args(argv)

    own_dir = args.data_dir is None
    data_dir = Path(tempfile.mkdtemp(prefix="paampc-soak-")) if own_dir else args.data_dir
    data_dir.mkdir(parents=True, exist_ok=True)
    db_file = (data_dir / "paampc.db").resolve()
    database_url = args.database_url or f"sqlite:///{db_file}"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(
        data_dir, port, database_url, *([] if args.access_log else ["--no-access-log"]), num_cpus=args.num_cpus
    )
    rec, stop, state, counts = Recorder(), threading.Event(), {}, {}
    threads: list[threading.Thread] = []
    sampler = None
    try:
        try:
            wait_up(base, proc, timeout=180, ready=True)
        except RuntimeError as exc:
            print(f"{exc}; see the serve-*.log in {data_dir}", file=sys.stderr)
            return 2
        sampler = Sampler(proc.pid, database_url, None if args.database_url else db_file, args.sample_s)
        with httpx.Client(base_url=base, timeout=60) as http:
            body = {"system": "cartpole", "seed": 1, "parameters": PARAMETERS, "lease_s": 60, "grace_s": 30}
            res = rec.request(http, "POST", "/api/v1/studies", json=body)
            assert res is not None and res.status_code == 201, res and res.text
            sid = res.json()["id"]
        duration_s = args.minutes * 60
        warmup_s = min(120.0, duration_s / 4)
        t0 = time.monotonic()
        print(f"soak: {args.robots} robots, jobs and trainings on {base} for {args.minutes:g} min", flush=True)
        print(f"{'t_s':>7} {'rss_mb':>8} {'tree_mb':>8} {'fds':>5} {'db_conn':>7} {'episodes':>8}", flush=True)
        for i in range(args.robots):
            name = f"robot-{i}"
            threads.append(
                threading.Thread(target=robot, args=(rec, base, sid, name, args.episode_s, stop, counts), daemon=True)
            )
        threads.append(threading.Thread(target=pipeline, args=(rec, base, args, stop, state), daemon=True))
        threads.append(threading.Thread(target=dashboard, args=(rec, base, sid, stop, state), daemon=True))
        for th in threads:
            th.start()
        while True:
            t = time.monotonic() - t0
            if proc.poll() is not None:
                print("serve exited during the soak", file=sys.stderr)
                break
            row = sampler.sample(t)
            trials = sum(counts.values())
            print(
                f"{row['t_s']:7.0f} {row['rss_mb']:8.1f} {row['tree_rss_mb']:8.1f} {row['fds']:5d} "
                f"{row['db_connections']:7d} {trials:8d}",
                flush=True,
            )
            if t >= duration_s:
                break
            time.sleep(min(args.sample_s, max(0.0, duration_s - t)))
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=70)
        if sampler is not None:
            sampler.close()
        stop_serve(proc)

    result = report(rec, sampler.samples if sampler else [], state, counts, warmup_s, args, database_url)
    log_text = "".join(p.read_text(errors="replace") for p in data_dir.glob("serve-*.log"))
    result["serve_log"] = {"tracebacks": log_text.count("Traceback"), "error_lines": log_text.count(" ERROR ")}
    print(
        f"serve.log: {result['serve_log']['tracebacks']} tracebacks, {result['serve_log']['error_lines']} ERROR lines"
    )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    if own_dir:
        shutil.rmtree(data_dir, ignore_errors=True)
    ok = result["server_errors"] == 0 and result["verdict"].get("rss_flat_within_10pct", False)
    ok = ok and result["verdict"]["fds_growth"] <= 0 and result["verdict"]["db_connections_growth"] <= 0
    return 0 if ok else 1


def report(rec, samples, state, counts, warmup_s, args, database_url) -> dict:
    endpoints = {}
    print(f"\n{'endpoint':48} {'n':>6} {'p50_ms':>8} {'p99_ms':>8}  statuses")
    for key in sorted(rec.status):
        lat = rec.latency.get(key, [])
        statuses = dict(sorted(rec.status[key].items()))
        endpoints[key] = {
            "n": len(lat),
            "p50_ms": round(percentile(lat, 50) * 1e3, 1),
            "p99_ms": round(percentile(lat, 99) * 1e3, 1),
            "statuses": statuses,
        }
        e = endpoints[key]
        print(f"{key:48} {e['n']:6d} {e['p50_ms']:8.1f} {e['p99_ms']:8.1f}  {statuses}")
    server_errors = sum(
        n for st in rec.status.values() for code, n in st.items() if code.isdigit() and int(code) >= 500
    )
    transport_errors = sum(n for st in rec.status.values() for code, n in st.items() if not code.isdigit())
    v = verdict(samples, warmup_s)
    jobs, trainings = state.get("jobs", []), state.get("trainings", [])
    print(f"\nepisodes: {sum(counts.values())}  jobs: {[s for _, s in jobs]}  trainings: {[s for _, s in trainings]}")
    print(f"5xx: {server_errors}  transport errors: {transport_errors}")
    for line in rec.server_errors[:10]:
        print(f"  {line}")
    print(f"after warm-up ({warmup_s:.0f} s): {json.dumps(v)}")
    return {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "database": database_url.split("://", 1)[0],
        "samples": samples,
        "endpoints": endpoints,
        "server_errors": server_errors,
        "server_error_examples": rec.server_errors[:20],
        "transport_errors": transport_errors,
        "trials_told": sum(counts.values()),
        "jobs": jobs,
        "trainings": trainings,
        "warmup_s": warmup_s,
        "verdict": v,
    }


if __name__ == "__main__":
    sys.exit(main())
