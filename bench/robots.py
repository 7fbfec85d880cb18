"""Ask latency of robots sharing one study over real HTTP, each telling every reward twice.

A ``paampc serve`` subprocess (SQLite in a temporary directory) and one study; each robot, a
thread with its own HTTP connection, runs ask → a simulated episode (a sleep) → tell, and sends
each tell a second time with the same request id (the retry of a robot whose answer was lost).
Prints the ask latency p50/p99 over every ask, the tell latency, the count of 5xx answers and
the count of told trials the study holds (one per episode expected). Target (issue 24): ask p99
<= 1.5 s with 8 robots, ask p50 <= 20 ms.

    OMP_NUM_THREADS=1 .venv/bin/python bench/robots.py [--robots 8] [--episodes 10] [--episode-s 0.05]
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import sys
import tempfile
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.helpers import free_port, serve, wait_up  # noqa: E402 - the tests' way to start `paampc serve`


def _reward(theta: dict[str, float]) -> float:
    """A smooth stand-in for an episode's reward: a quadratic about the middle of the θ seen."""
    return -sum((v - 1.0) ** 2 for v in theta.values())


class Tally:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.asks: list[float] = []
        self.tells: list[float] = []
        self.statuses: list[int] = []

    def timed(self, c: httpx.Client, path: str, body: dict, into: list[float]) -> httpx.Response:
        t0 = time.perf_counter()
        res = c.post(path, json=body)
        dt = time.perf_counter() - t0
        with self.lock:
            into.append(dt)
            self.statuses.append(res.status_code)
        res.raise_for_status()
        return res


def robot(base: str, study_id: str, name: str, episodes: int, episode_s: float, tally: Tally) -> None:
    rng = random.Random(name)
    with httpx.Client(base_url=f"{base}/api/v1/studies/{study_id}", timeout=120) as c:
        for _ in range(episodes):
            trial = tally.timed(c, "/ask", {"client_id": name}, tally.asks).json()
            time.sleep(rng.uniform(0.5, 1.5) * episode_s)
            body = {"reward": _reward(trial["theta"]), "request_id": uuid.uuid4().hex}
            for _retry in range(2):
                tally.timed(c, f"/trials/{trial['trial_id']}/tell", body, tally.tells)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=8, help="robots (threads) on the study")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per robot")
    ap.add_argument("--episode-s", type=float, default=0.05, help="mean length of a simulated episode, s")
    ap.add_argument("--system", default="cartpole", help="the study's system")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="paampc-robots-") as tmp:
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        proc = serve(Path(tmp), port, f"sqlite:///{Path(tmp) / 'jobs.db'}")
        try:
            wait_up(base, proc, timeout=180)
            with httpx.Client(base_url=f"{base}/api/v1", timeout=60) as api:
                res = api.post("/studies", json={"system": args.system, "seed": 0})
                res.raise_for_status()
                study_id = res.json()["id"]
                tally = Tally()
                t0 = time.perf_counter()
                with ThreadPoolExecutor(args.robots) as pool:
                    runs = [
                        pool.submit(robot, base, study_id, f"robot-{i}", args.episodes, args.episode_s, tally)
                        for i in range(args.robots)
                    ]
                    for run in runs:
                        run.result()
                wall = time.perf_counter() - t0
                page = api.get(f"/studies/{study_id}/trials", params={"limit": 500}).json()
        finally:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)

    ms = lambda v, q: float(np.percentile(np.array(v) * 1e3, q))  # noqa: E731
    told = sum(t["status"] in ("completed", "failed") for t in page["items"])
    print(
        f"{args.robots} robots × {args.episodes} episodes ({args.system}, episodes of ~{args.episode_s:g} s, "
        f"each tell sent twice), {wall:.1f} s: ask p50 {ms(tally.asks, 50):.1f} ms p99 {ms(tally.asks, 99):.0f} ms "
        f"max {ms(tally.asks, 100):.0f} ms; tell p50 {ms(tally.tells, 50):.1f} ms p99 {ms(tally.tells, 99):.0f} ms; "
        f"5xx {sum(s >= 500 for s in tally.statuses)}; told trials {told} of {page['total']} "
        f"(episodes {args.robots * args.episodes})",
        flush=True,
    )


if __name__ == "__main__":
    main()
