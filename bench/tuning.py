"""Ask/tell latency of the tuning service and the time of one TuRBO step, in one run.

TuRBO step (GP fit + Thompson sampling on Sobol candidates) for d = 5 and d = 11 with 20, 100
and 300 observations; over real HTTP (uvicorn on loopback), tell latency and ask latency once
the background precomputation has caught up (the normal case: a robot takes seconds to run an
episode) and when it has not (ask right after tell), for d = 5 cartpole and d = 11 Mini Wheelbot studies.

    .venv/bin/python bench/tuning.py
"""

from __future__ import annotations

import socket
import tempfile
import threading
import time
import warnings
from pathlib import Path

import httpx
import numpy as np
import uvicorn

from api.app import create_app
from services.models import StudyRow, TrialRow, utcnow
from services.service import ServiceSettings, SynthesisService
from services.tuning import COMPLETED
from workers.systems import get_system
from workers.turbo import TurboSettings, replay, turbo_suggest


def _objective(x: np.ndarray) -> np.ndarray:
    return -np.sum((x - 0.4) ** 2, axis=-1)


def turbo_step_time(dim: int, n: int, repeats: int = 3) -> float:
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(n, dim))
    y = _objective(x) + 0.01 * rng.normal(size=n)
    st = TurboSettings()
    state = replay(list(y), dim, st)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        turbo_suggest(x, y, np.zeros((0, dim)), state, st, seed=i)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _seed_study(service: SynthesisService, study_id: str, n: int) -> None:
    """Insert n told trials directly (setting up 300 trials through ask/tell would take minutes)."""
    rng = np.random.default_rng(1)
    with service.jobs.session() as s:
        study = s.get(StudyRow, study_id)
        params = study.parameters
        for k in range(n):
            x = rng.uniform(size=len(params))
            theta = {p["name"]: p["lower"] + xi * (p["upper"] - p["lower"]) for p, xi in zip(params, x, strict=True)}
            s.add(
                TrialRow(
                    study_id=study_id,
                    number=k,
                    theta=theta,
                    x=x.tolist(),
                    status=COMPLETED,
                    reward=float(_objective(x)),
                    client_id="seed",
                    told_seq=k + 1,
                    created_at=utcnow(),
                    finished_at=utcnow(),
                )
            )
        s.commit()


def http_latencies(n: int, system: str = "cartpole", rounds: int = 8) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        service = SynthesisService(ServiceSettings(data_dir=Path(tmp)), start_scheduler=False)
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        server = uvicorn.Server(uvicorn.Config(create_app(service=service), port=port, log_level="warning"))
        threading.Thread(target=server.run, daemon=True).start()
        base = f"http://127.0.0.1:{port}/api/v1"
        with httpx.Client(timeout=60) as c:
            while True:
                try:
                    c.get(f"{base}/health")
                    break
                except httpx.HTTPError:
                    time.sleep(0.05)
            sid = c.post(f"{base}/studies", json={"seed": 0, "system": system}).json()["id"]
            _seed_study(service, sid, n)
            warm_ask, cold_ask, tells = [], [], []
            for i in range(rounds):
                service.tuning.precompute(sid)  # as the background thread would after the last tell
                t0 = time.perf_counter()
                trial = c.post(f"{base}/studies/{sid}/ask", json={"client_id": "r"}).json()
                warm_ask.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                c.post(f"{base}/studies/{sid}/trials/{trial['trial_id']}/tell", json={"reward": -0.1 * i})
                tells.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                trial = c.post(f"{base}/studies/{sid}/ask", json={"client_id": f"other-{i}"}).json()
                cold_ask.append(time.perf_counter() - t0)
                c.post(f"{base}/studies/{sid}/trials/{trial['trial_id']}/tell", json={"reward": -0.2 * i})
        server.should_exit = True
        service.close()
    ms = lambda v, q: float(np.percentile(np.array(v) * 1e3, q))  # noqa: E731
    return {
        "ask_p50": ms(warm_ask, 50),
        "ask_p99": ms(warm_ask, 99),
        "cold_ask_p50": ms(cold_ask, 50),
        "tell_p50": ms(tells, 50),
        "tell_p99": ms(tells, 99),
    }


def main() -> None:
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # torch.jit notices from gpytorch
    warnings.filterwarnings("ignore", category=UserWarning)
    warnings.filterwarnings("ignore", message="A not p.d., added jitter")  # GP Cholesky jitter notices
    print("== TuRBO step (GP fit + 5000-candidate Thompson sample), median of 3 ==")
    for dim in (5, 11):
        for n in (20, 100, 300):
            print(f"d = {dim:2d}, {n:3d} observations: {turbo_step_time(dim, n):.2f} s")
    for system in ("cartpole", "wheelbot"):
        dim = get_system(system).n_theta
        print(f"== HTTP ask/tell, d = {dim} {system} study (8 rounds each) ==")
        for n in (20, 100, 300):
            r = http_latencies(n, system)
            print(
                f"{n:3d} trials: ask p50 {r['ask_p50']:.1f} ms p99 {r['ask_p99']:.1f} ms (precomputed); "
                f"ask right after a tell p50 {r['cold_ask_p50']:.0f} ms; tell p50 {r['tell_p50']:.1f} ms "
                f"p99 {r['tell_p99']:.1f} ms"
            )
    print("target: ask p50 <= 50 ms for d = 11 with 100 trials")


if __name__ == "__main__":
    main()
