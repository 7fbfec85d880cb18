"""Suggestions are computed once per study version on a bounded pool (issue 24): concurrent asks
of one study share one computation, a full queue answers 503 with Retry-After, and twenty
parallel asks against a real ``paampc serve`` leave its memory where it was."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

import services.suggestions as suggestions
from api.app import create_app
from api.errors import domain_response
from services.job_store import JobStore
from services.service import ServiceSettings, SynthesisService
from services.tuning import TuningEngine
from tests.helpers import STUDY_SPEC, free_port, reward_of, serve, wait_up
from workers.errors import ServiceBusyError


@pytest.fixture
def counted(monkeypatch):
    """Every suggestion computation, as (study, version, k)."""
    calls: list[tuple[str, int, int]] = []
    real = suggestions.suggest

    def suggest(study, trials, k=1):
        calls.append((study.id, study.version, k))
        time.sleep(0.05)  # long enough for the asks to meet
        return real(study, trials, k)

    monkeypatch.setattr(suggestions, "suggest", suggest)
    return calls


def test_parallel_asks_of_one_study_share_each_computation(tmp_path, counted):
    jobs = JobStore(f"sqlite:///{tmp_path / 'paampc.db'}")
    engine = TuningEngine(jobs)
    try:
        study, _ = engine.create_study(dict(STUDY_SPEC))
        for _ in range(6):  # past the initial point and the design: the GP decides
            t = engine.ask(study.id, "seed")
            engine.tell(study.id, t.number, reward_of(t.theta), False, None, None)
        assert engine.wait_idle(60)
        counted.clear()
        with ThreadPoolExecutor(10) as pool:
            trials = list(pool.map(lambda i: engine.ask(study.id, f"robot-{i}"), range(10)))
        assert len({t.number for t in trials}) == 10
        assert len({tuple(t.x) for t in trials}) == 10
        assert engine.wait_idle(60)
        # each version of the study computed once (the precompute and the asks share it)
        assert len(counted) == len(set(counted)), counted
        assert len(counted) <= 11
    finally:
        engine.close()
        jobs.engine.dispose()


def test_concurrent_computes_of_one_version_are_one_computation(tmp_path, counted):
    jobs = JobStore(f"sqlite:///{tmp_path / 'paampc.db'}")
    engine = TuningEngine(jobs)
    try:
        study, _ = engine.create_study(dict(STUDY_SPEC))
        assert engine.wait_idle(60)
        cache = engine.suggestions
        cache._cache.clear()
        counted.clear()
        row = engine.get_study(study.id)
        with ThreadPoolExecutor(8) as pool:
            results = list(pool.map(lambda _: cache.compute(row, lambda: engine.trials(study.id), 1), range(8)))
        assert len(counted) == 1
        for r in results:
            np.testing.assert_array_equal(r, results[0])
    finally:
        engine.close()
        jobs.engine.dispose()


def test_a_full_queue_is_a_503_with_retry_after(tmp_path, monkeypatch):
    gate = threading.Event()
    real = suggestions.suggest

    def slow(study, trials, k=1):
        gate.wait(30)
        return real(study, trials, k)

    monkeypatch.setattr(suggestions, "suggest", slow)
    monkeypatch.setattr(suggestions, "POOL_WORKERS", 1)
    monkeypatch.setattr(suggestions, "POOL_QUEUE", 1)
    response = domain_response(ServiceBusyError("suggestion computations", 1, 2))
    assert response.status_code == 503 and response.headers["Retry-After"] == "2"
    svc = SynthesisService(ServiceSettings(data_dir=tmp_path), start_scheduler=False)
    try:
        with TestClient(create_app(service=svc)) as c:
            ids = [c.post("/api/v1/studies", json={"system": "cartpole", "seed": i}).json()["id"] for i in range(3)]
            # the first study's precompute holds the one worker, the second's waits in the queue,
            # the third finds the queue full: its ask needs a computation of its own
            answer = c.post(f"/api/v1/studies/{ids[2]}/ask", json={"client_id": "r"})
            assert answer.status_code == 503, answer.text
            assert answer.headers["retry-after"] == str(suggestions.RETRY_AFTER_S)
            assert answer.json()["type"] == "urn:paampc:problem:busy"
            gate.set()
            assert svc.tuning.wait_idle(60)
            assert c.post(f"/api/v1/studies/{ids[2]}/ask", json={"client_id": "r"}).status_code == 200
    finally:
        gate.set()
        svc.close()


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_twenty_parallel_asks_keep_a_real_serve_within_its_memory(tmp_path, ray_address):
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(tmp_path, port, f"sqlite:///{tmp_path / 'jobs.db'}", "--no-training", "--ray-address", ray_address)
    try:
        wait_up(base, proc)
        api = f"{base}/api/v1"
        with httpx.Client(timeout=300) as c:
            rng = np.random.default_rng(0)
            studies = []
            for i in range(21):
                sid = c.post(f"{api}/studies", json={"system": "wheelbot", "seed": i}).json()["id"]
                params = c.get(f"{api}/studies/{sid}").json()["parameters"]
                for _ in range(30):  # told by hand: the GP decides from the first ask on
                    theta = {p["name"]: p["lower"] + rng.uniform() * (p["upper"] - p["lower"]) for p in params}
                    c.post(f"{api}/studies/{sid}/trials", json={"theta": theta, "reward": -rng.uniform()})
                studies.append(sid)
            warm = c.post(f"{api}/studies/{studies[20]}/ask", json={"client_id": "warm-up"})  # torch's imports
            assert warm.status_code == 200, warm.text
            time.sleep(3)
            start = _rss_mb(proc.pid)
            peak = [start]
            done = threading.Event()

            def sample() -> None:
                while not done.is_set():
                    peak.append(_rss_mb(proc.pid))
                    time.sleep(0.05)

            sampler = threading.Thread(target=sample)
            sampler.start()

            def ask(sid: str, client: str) -> int:
                with httpx.Client(timeout=300) as own:
                    for _ in range(20):
                        r = own.post(f"{api}/studies/{sid}/ask", json={"client_id": client})
                        if r.status_code != 503:
                            return r.status_code
                        time.sleep(float(r.headers["retry-after"]))
                    return 503

            try:
                with ThreadPoolExecutor(20) as pool:
                    one = list(pool.map(lambda i: ask(studies[0], f"client-{i}"), range(20)))
                    many = list(pool.map(lambda i: ask(studies[i], f"client-{i}"), range(20)))
            finally:
                done.set()
                sampler.join()
            assert one == [200] * 20 and many == [200] * 20
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and _rss_mb(proc.pid) > start + 100:
                time.sleep(0.5)
            end = _rss_mb(proc.pid)
            print(f"RSS of serve: start {start:.0f} MB, peak {max(peak):.0f} MB, after {end:.0f} MB")
            assert max(peak) - start <= 300, (start, max(peak))
            assert end - start <= 100, (start, end)
    finally:
        proc.terminate()
        proc.wait(30)
