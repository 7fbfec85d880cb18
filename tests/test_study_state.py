"""A study's state kept incrementally (both database backends): the counts, the best trial and
the TuRBO state it stores equal what its trials say; two engines on one database (two serve
processes) lose no update; concurrent robots over real HTTP with retried tells leave exactly
one told trial per episode."""

from __future__ import annotations

import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
import uvicorn

from api.app import create_app
from services.job_store import JobStore
from services.service import ServiceSettings, SynthesisService
from services.suggestions import COMPLETED, FAILED, turbo_settings
from services.tuning import TuningEngine
from tests.helpers import STUDY_SPEC, reward_of
from workers.turbo import replay


def _state_from_trials(engine: TuningEngine, study_id: str) -> dict:
    """What the study's stored state must be, recomputed from every trial."""
    study, trials = engine.get_study(study_id), engine.trials(study_id)
    told = sorted((t for t in trials if t.status in (COMPLETED, FAILED)), key=lambda t: t.told_seq)
    best = max(sorted(told, key=lambda t: t.number), key=lambda t: t.reward, default=None)  # first of equals
    return {
        "n_trials": len(trials),
        "numbers": [t.number for t in trials],
        "n_told": len(told),
        "told_seq": [t.told_seq for t in told],
        "n_failed": sum(t.status == FAILED for t in trials),
        "n_abandoned": sum(t.status == "abandoned" for t in trials),
        "best": None if best is None else (best.number, best.reward),
        "turbo_state": replay([t.reward for t in told], len(study.parameters), turbo_settings(study)).to_json(),
    }


def _stored(engine: TuningEngine, study_id: str) -> dict:
    study = engine.get_study(study_id)
    return {
        "n_trials": study.n_trials,
        "numbers": list(range(study.n_trials)),
        "n_told": study.n_told,
        "told_seq": list(range(1, study.n_told + 1)),
        "n_failed": study.n_failed,
        "n_abandoned": study.n_abandoned,
        "best": None if study.best_number is None else (study.best_number, study.best_reward),
        "turbo_state": study.turbo_state,
    }


@pytest.fixture
def engines(database_url):
    """Two engines on one database, each with its own connection pool: two serve processes."""
    stores = [JobStore(database_url), JobStore(database_url)]
    engs = [TuningEngine(store) for store in stores]
    yield engs
    for eng, store in zip(engs, stores, strict=True):
        eng.close()
        store.engine.dispose()


def test_stored_state_equals_what_the_trials_say_after_every_kind_of_change(engines):
    engine = engines[0]
    study, _ = engine.create_study({**STUDY_SPEC, "lease_s": 0.05, "grace_s": 60.0})
    assert _stored(engine, study.id) == _state_from_trials(engine, study.id)
    for i in range(8):
        t = engine.ask(study.id, f"robot-{i % 3}")
        for _ in range(2):  # a tell and its retry
            if i % 4 == 3:
                engine.tell(study.id, t.number, None, True, "fell over", None)
            else:
                engine.tell(study.id, t.number, reward_of(t.theta), False, None, f"req-{i}")
        assert _stored(engine, study.id) == _state_from_trials(engine, study.id)
    engine.add_trial(study.id, t.theta, 5.0, False, None, "by-hand", "hand-1")
    slow = engine.ask(study.id, "slow")
    time.sleep(0.1)
    engine.ask(study.id, "fast")  # expires the slow robot's lease
    assert _stored(engine, study.id) == _state_from_trials(engine, study.id)
    engine.tell(study.id, slow.number, 0.5, False, None, None)  # late, within grace
    engine.close_study(study.id)  # abandons the fast robot's trial
    expected = _state_from_trials(engine, study.id)
    assert _stored(engine, study.id) == expected
    assert expected["best"][1] == 5.0 and expected["n_abandoned"] == 1 and expected["n_failed"] == 2


def test_the_best_of_equal_rewards_is_the_first_trial_whichever_is_told_first(engines):
    engine = engines[0]
    study, _ = engine.create_study(STUDY_SPEC)
    first, second = engine.ask(study.id, "a"), engine.ask(study.id, "b")
    engine.tell(study.id, second.number, 0.7, False, None, None)
    engine.tell(study.id, first.number, 0.7, False, None, None)
    assert _stored(engine, study.id)["best"] == (first.number, 0.7) == _state_from_trials(engine, study.id)["best"]


def test_two_engines_on_one_database_lose_no_update(engines):
    """Robots asking and telling through two engines at once: every trial number once, every
    tell counted, the state equal to its trials' (a lost update would leave a count behind)."""
    study, _ = engines[0].create_study(STUDY_SPEC)
    for eng in engines:  # the suggestion cache of each is kept warm, as the background thread does
        eng.precompute(study.id)

    def robot(k: int) -> list[int]:
        eng = engines[k % 2]
        numbers = []
        for _ in range(3):
            t = eng.ask(study.id, f"robot-{k}")
            eng.tell(study.id, t.number, reward_of(t.theta), False, None, None)
            numbers.append(t.number)
        return numbers

    with ThreadPoolExecutor(6) as pool:
        numbers = sorted(n for ns in pool.map(robot, range(6)) for n in ns)
    assert numbers == list(range(18))
    assert _stored(engines[1], study.id) == _state_from_trials(engines[1], study.id)


@pytest.fixture
def http_service(database_url, tmp_path):
    """A service on real HTTP (uvicorn on loopback), on either backend."""
    service = SynthesisService(ServiceSettings(data_dir=tmp_path, database_url=database_url), start_scheduler=False)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(service=service), port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}/api/v1"
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    yield base, service
    server.should_exit = True
    thread.join(timeout=10)
    service.close()


def test_eight_robots_with_retried_tells_leave_one_told_trial_per_episode(http_service):
    base, _ = http_service
    with httpx.Client(timeout=120) as c:
        sid = c.post(f"{base}/studies", json={"system": "cartpole", "seed": 5}).json()["id"]

        def robot(k: int) -> list[int]:
            told = []
            with httpx.Client(timeout=120) as rc:
                for episode in range(3):
                    trial = rc.post(f"{base}/studies/{sid}/ask", json={"client_id": f"robot-{k}"}).json()
                    body = {"reward": -0.1 * k - 0.01 * episode, "request_id": f"robot-{k}-episode-{episode}"}
                    url = f"{base}/studies/{sid}/trials/{trial['trial_id']}/tell"
                    answers = [rc.post(url, json=body) for _ in range(3)]  # the robot retries its tell
                    assert [a.status_code for a in answers] == [200, 200, 200]
                    assert len({a.json()["finished_at"] for a in answers}) == 1  # one tell took effect
                    told.append(trial["trial_id"])
            return told

        with ThreadPoolExecutor(8) as pool:
            told = [n for ns in pool.map(robot, range(8)) for n in ns]
        study = c.get(f"{base}/studies/{sid}").json()
    assert sorted(told) == list(range(24))
    assert len(study["trials"]) == 24 and all(t["status"] == "completed" for t in study["trials"])
    assert sorted(t["robot_id"] for t in study["trials"]) == sorted(f"robot-{k}" for k in range(8) for _ in range(3))
    assert len(study["trust_region"]["history"]) == 24  # the TuRBO state advanced once per episode
