"""Ask/tell latency of the tuning service and the time of one TuRBO step, in one run.

TuRBO step (GP fit + Thompson sampling on Sobol candidates) for d = 5 and d = 11 with 20 to
1,000 observations; over real HTTP (uvicorn on loopback), tell latency, GET /studies/{id}, and
ask latency once the background precomputation has caught up (the normal case: a robot takes
seconds to run an episode) and when it has not (ask right after tell: one TuRBO step), for
d = 5 cartpole and d = 11 Mini Wheelbot studies. Targets (issues 13 and 24): ask p50 <= 20 ms
and GET <= 50 ms at 1,000 trials, d = 11; one step <= 0.15 s at 100 trials and <= 0.3 s at
1,000; an ask right after a tell <= 0.5 s at 1,000 trials.

    OMP_NUM_THREADS=1 .venv/bin/python bench/tuning.py [--trials 20,100,300,1000]

With ``--baseline DIR`` (a checkout of older code: ``git worktree add DIR REV``) every
measurement runs on that code and on this one alternately, each in a fresh process, and the
ratios after/before are printed:

    git worktree add /tmp/turbo-base REV
    OMP_NUM_THREADS=1 .venv/bin/python bench/tuning.py --baseline /tmp/turbo-base \
        --trials 100,1000 --systems wheelbot --rounds 3

With ``--peers optuna-tpe,optuna-gp`` (``pip install optuna``) one suggestion of each peer on
the same problem is timed beside paampc's TuRBO step, each in a fresh process:

    OMP_NUM_THREADS=1 .venv/bin/python bench/tuning.py --peers optuna-tpe,optuna-gp \
        --trials 20,100,300 --systems wheelbot
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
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
from services.suggestions import COMPLETED, turbo_settings
from workers.systems import get_system
from workers.turbo import TurboSettings, replay, turbo_suggest

ROOT = Path(__file__).resolve().parents[1]


def _objective(x: np.ndarray) -> np.ndarray:
    return -np.sum((x - 0.4) ** 2, axis=-1)


def turbo_step_time(dim: int, n: int, repeats: int = 3) -> float:
    """One TuRBO step's wall-clock time, median of ``repeats``: :func:`turbo_step_times`."""
    return turbo_step_times(dim, n, repeats)[0]


def turbo_step_times(dim: int, n: int, repeats: int = 3) -> tuple[float, float]:
    """One TuRBO step with ``n`` observations in d = ``dim``: the medians of its wall-clock time
    and of its process CPU time (the second is less moved by other work on a shared machine)."""
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(n, dim))
    y = _objective(x) + 0.01 * rng.normal(size=n)
    st = TurboSettings()
    state = replay(list(y), dim, st)
    wall, cpu = [], []
    for i in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        turbo_suggest(x, y, np.zeros((0, dim)), state, st, seed=i)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


PEERS = ("optuna-tpe", "optuna-gp")
"""Suggesters a user might pick instead (``pip install optuna``): Optuna's TPE and GP samplers."""


def peer_step_time(peer: str, dim: int, n: int, repeats: int = 3) -> float:
    """One suggestion of a peer with ``n`` told trials of the same problem as
    :func:`turbo_step_time` (d parameters in [0, 1], maximised), median of ``repeats``: Optuna's
    ask with every parameter's distribution given, so that the sampler runs in it."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(n, dim))
    y = _objective(x) + 0.01 * rng.normal(size=n)
    dists = {f"x{i}": optuna.distributions.FloatDistribution(0.0, 1.0) for i in range(dim)}
    times = []
    for i in range(repeats):
        sampler = (
            optuna.samplers.TPESampler(seed=i, multivariate=True)
            if peer == "optuna-tpe"
            else optuna.samplers.GPSampler(seed=i)
        )
        study = optuna.create_study(direction="maximize", sampler=sampler)
        study.add_trials(
            [
                optuna.trial.create_trial(
                    params=dict(zip(dists, row, strict=True)), distributions=dists, value=float(v)
                )
                for row, v in zip(x, y, strict=True)
            ]
        )
        t0 = time.perf_counter()
        study.ask(fixed_distributions=dists)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _seed_study(service: SynthesisService, study_id: str, n: int) -> None:
    """Insert n told trials directly, with the study's counts and TuRBO state as ask/tell would
    leave them (setting up 1,000 trials through ask/tell would take an hour of TuRBO steps)."""
    rng = np.random.default_rng(1)
    with service.jobs.session() as s:
        study = s.get(StudyRow, study_id)
        params = study.parameters
        rewards = []
        for k in range(n):
            x = rng.uniform(size=len(params))
            theta = {p["name"]: p["lower"] + xi * (p["upper"] - p["lower"]) for p, xi in zip(params, x, strict=True)}
            rewards.append(float(_objective(x)))
            s.add(
                TrialRow(
                    study_id=study_id,
                    number=k,
                    theta=theta,
                    x=x.tolist(),
                    status=COMPLETED,
                    reward=rewards[-1],
                    client_id="seed",
                    robot_id="seed",
                    told_seq=k + 1,
                    created_at=utcnow(),
                    finished_at=utcnow(),
                )
            )
        study.n_trials = study.n_told = n
        study.best_number = int(np.argmax(rewards))
        study.best_reward = rewards[study.best_number]
        study.turbo_state = replay(rewards, len(params), turbo_settings(study)).to_json()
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
            service.tuning.suggestions.changed(sid)  # as after the last of those tells
            warm_ask, cold_ask, tells, gets, pages = [], [], [], [], []
            idle = lambda: service.tuning.wait_idle(timeout=900)  # noqa: E731
            for i in range(rounds):
                idle()  # the robot ran its last episode meanwhile: the next θ is ready
                t0 = time.perf_counter()
                c.get(f"{base}/studies/{sid}").raise_for_status()
                gets.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                c.get(f"{base}/studies/{sid}/trials", params={"limit": 50}).raise_for_status()
                pages.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                trial = c.post(f"{base}/studies/{sid}/ask", json={"client_id": "r"}).json()
                warm_ask.append(time.perf_counter() - t0)
                idle()  # its episode
                t0 = time.perf_counter()
                c.post(f"{base}/studies/{sid}/trials/{trial['trial_id']}/tell", json={"reward": -0.1 * i})
                tells.append(time.perf_counter() - t0)
                t0 = time.perf_counter()  # another robot asks at once: it waits for the step under way
                trial = c.post(f"{base}/studies/{sid}/ask", json={"client_id": f"other-{i}"}).json()
                cold_ask.append(time.perf_counter() - t0)
                idle()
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
        "get_p50": ms(gets, 50),
        "page_p50": ms(pages, 50),
    }


def _measure(spec: str) -> dict:
    """One measurement by name: ``step:D:N`` (one TuRBO step, d = D, N observations) or
    ``http:SYSTEM:N:ROUNDS`` (the HTTP latencies of a study of N trials)."""
    kind, *args = spec.split(":")
    if kind == "step":
        wall, cpu = turbo_step_times(int(args[0]), int(args[1]))
        return {"step_s": wall, "cpu_s": cpu}
    if kind == "peer":
        return {"step_s": peer_step_time(args[0], int(args[1]), int(args[2]))}
    return http_latencies(int(args[1]), args[0], rounds=int(args[2]))


def _measure_with(code: str | None, spec: str) -> dict:
    """The measurement in a fresh process on the code at ``code`` (a checkout; None: this one)."""
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = code
    out = subprocess.run(
        [sys.executable, __file__, "--measure", spec], env=env, cwd=code or ROOT, capture_output=True, text=True
    )
    lines = out.stdout.strip().splitlines()
    if not lines or not lines[-1].startswith("{"):
        raise RuntimeError(f"{spec} on {code or 'this checkout'} failed:\n{out.stderr[-2000:]}")
    if out.returncode:  # measured, then died on the way out (a step still running at exit)
        print(f"({spec} on {code or 'this checkout'} exited with {out.returncode} after measuring)", flush=True)
    return json.loads(lines[-1])


def _report(system_or_dim: str, n: int, r: dict, step_s: float | None) -> str:
    steps = f" ({r['cold_ask_p50'] / 1e3 / step_s:.2f} TuRBO steps)" if step_s else ""
    return (
        f"{system_or_dim}, {n:4d} trials: ask p50 {r['ask_p50']:.1f} ms p99 {r['ask_p99']:.1f} ms (precomputed); "
        f"ask right after a tell p50 {r['cold_ask_p50']:.0f} ms{steps}; tell p50 {r['tell_p50']:.1f} ms "
        f"p99 {r['tell_p99']:.1f} ms; GET study p50 {r['get_p50']:.1f} ms, a page of 50 trials {r['page_p50']:.1f} ms"
    )


def compare(baseline: str, sizes: list[int], systems: list[str], rounds: int, http: bool = True) -> None:
    """Every measurement on the baseline checkout and on this one, alternately, each in a fresh
    process (the machine's load falls on both alike); ``http`` False: the steps only."""
    for system in systems:
        dim = get_system(system).n_theta
        for n in sizes:
            old = _measure_with(baseline, f"step:{dim}:{n}")
            new = _measure_with(None, f"step:{dim}:{n}")
            print(
                f"TuRBO step, d = {dim:2d}, {n:4d} observations: before {old['step_s']:.3f} s, after "
                f"{new['step_s']:.3f} s, after/before {new['step_s'] / old['step_s']:.3f}; CPU before "
                f"{old['cpu_s']:.3f} s, after {new['cpu_s']:.3f} s, after/before {new['cpu_s'] / old['cpu_s']:.3f}",
                flush=True,
            )
        if not http:
            continue
        for n in sizes:
            old = _measure_with(baseline, f"http:{system}:{n}:{rounds}")
            new = _measure_with(None, f"http:{system}:{n}:{rounds}")
            print("before: " + _report(system, n, old, None), flush=True)
            print("after:  " + _report(system, n, new, None), flush=True)
            print(
                f"ask right after a tell, after/before {new['cold_ask_p50'] / old['cold_ask_p50']:.3f}; "
                f"ask p50 after/before {new['ask_p50'] / old['ask_p50']:.2f}",
                flush=True,
            )


def compare_peers(peers: list[str], sizes: list[int], systems: list[str]) -> None:
    """One suggestion of paampc's TuRBO and of each peer at each size, each in a fresh process."""
    for dim in sorted({get_system(system).n_theta for system in systems}):
        for n in sizes:
            ours = _measure_with(None, f"step:{dim}:{n}")["step_s"]
            theirs = {p: _measure_with(None, f"peer:{p}:{dim}:{n}")["step_s"] for p in peers}
            print(
                f"one suggestion, d = {dim:2d}, {n:4d} observations: paampc TuRBO {ours * 1e3:.0f} ms, "
                + ", ".join(f"{p} {t * 1e3:.0f} ms (TuRBO/{p} {ours / t:.2f})" for p, t in theirs.items()),
                flush=True,
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", default="20,100,300,1000", help="comma-separated study sizes")
    ap.add_argument("--systems", default="cartpole,wheelbot", help="comma-separated systems of the HTTP studies")
    ap.add_argument("--rounds", type=int, default=8, help="ask/tell rounds per HTTP study")
    ap.add_argument("--baseline", help="a checkout of the code to compare with (git worktree add DIR REV)")
    ap.add_argument(
        "--peers",
        help=f"comma-separated peers ({', '.join(PEERS)}; pip install optuna): time one suggestion of each "
        "beside paampc's TuRBO step, and nothing else",
    )
    ap.add_argument("--steps-only", action="store_true", help="with --baseline: the TuRBO steps, no HTTP study")
    ap.add_argument("--measure", help=argparse.SUPPRESS)
    args = ap.parse_args()
    sizes = [int(n) for n in args.trials.split(",")]
    systems = args.systems.split(",")
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # torch.jit notices from gpytorch
    warnings.filterwarnings("ignore", category=UserWarning)
    warnings.filterwarnings("ignore", message="A not p.d., added jitter")  # GP Cholesky jitter notices
    if args.measure:
        print(json.dumps(_measure(args.measure)))
        return
    if args.peers:
        compare_peers(args.peers.split(","), sizes, systems)
        return
    if args.baseline:
        compare(args.baseline, sizes, systems, args.rounds, http=not args.steps_only)
        return
    print("== TuRBO step (GP fit + Thompson sample on the candidates), median of 3 ==")
    step_s = {}
    for dim in sorted({get_system(system).n_theta for system in systems}):
        for n in sizes:
            step_s[dim, n] = turbo_step_time(dim, n)
            print(f"d = {dim:2d}, {n:4d} observations: {step_s[dim, n]:.3f} s", flush=True)
    for system in systems:
        dim = get_system(system).n_theta
        print(f"== HTTP ask/tell, d = {dim} {system} study ({args.rounds} rounds each) ==")
        for n in sizes:
            r = http_latencies(n, system, rounds=args.rounds)
            print(_report(system, n, r, step_s[dim, n]), flush=True)
    print(
        f"ratios to the targets at {sizes[-1]} trials, d = {dim}: ask p50 / 20 ms = {r['ask_p50'] / 20:.2f}, "
        f"GET / 50 ms = {r['get_p50'] / 50:.2f}, ask right after a tell / 500 ms = {r['cold_ask_p50'] / 500:.2f}, "
        f"one step / {'0.3' if sizes[-1] >= 1000 else '0.15'} s = "
        f"{step_s[dim, sizes[-1]] / (0.3 if sizes[-1] >= 1000 else 0.15):.2f} (targets: <= 1)"
    )


if __name__ == "__main__":
    main()
