"""Several robots on one study: one ask for q robots gives q distinct θ from one GP fit, each
trial records the robot that runs it, a retried ask returns the same batch, tells work as for one
robot, a bad q or robot list is a 422 naming the field. On SQLite and PostgreSQL, with the real
service, engine and TuRBO (no mocks)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from api.app import create_app
from api.client import TuningClient
from services.service import ServiceSettings, SynthesisService
from workers.turbo import TurboSettings, replay, sobol_batch, turbo_suggest, turbo_suggest_batch

PARAMETERS = [
    {"name": "M", "lower": 0.3, "upper": 0.7, "initial": 0.5},
    {"name": "m_add", "lower": 0.0, "upper": 0.2},
    {"name": "C2", "lower": 0.5, "upper": 2.0},
]
ROBOTS = ["cart-1", "cart-2", "cart-3", "cart-4"]


def reward_of(theta: dict[str, float]) -> float:
    """A smooth stand-in for an episode: best at M = 0.6, C2 = 1.4."""
    return 1.0 - (theta["M"] - 0.6) ** 2 / 0.1 - (theta["C2"] - 1.4) ** 2 / 0.5


@pytest.fixture
def client(tmp_path, database_url):
    service = SynthesisService(ServiceSettings(data_dir=tmp_path, database_url=database_url), start_scheduler=False)
    with TestClient(create_app(service=service), base_url="http://127.0.0.1") as c:
        yield c
    service.close()


def _study(client: TestClient, strategy: str = "turbo", seed: int = 5) -> str:
    body = {"system": "cartpole", "strategy": strategy, "seed": seed, "parameters": PARAMETERS}
    res = client.post("/api/v1/studies", json=body)
    assert res.status_code == 201, res.text
    return res.json()["id"]


def _ask(client: TestClient, study: str, **body) -> dict:
    res = client.post(f"/api/v1/studies/{study}/ask", json={"client_id": "lab", **body})
    assert res.status_code == 200, res.text
    return res.json()


def _within_bounds(theta: dict[str, float]) -> bool:
    return all(p["lower"] <= theta[p["name"]] <= p["upper"] for p in PARAMETERS)


def test_a_batch_of_four_robots_rounds_of_ask_and_tell(client):
    study = _study(client)
    seen: set[tuple[float, ...]] = set()
    for round_ in range(3):  # the initial point and the design, then two rounds of the GP
        batch = _ask(client, study, q=4, robots=ROBOTS)
        trials = batch["trials"]
        assert [t["robot_id"] for t in trials] == ROBOTS
        assert [t["trial_id"] for t in trials] == list(range(4 * round_, 4 * round_ + 4))
        assert (batch["trial_id"], batch["theta"], batch["robot_id"]) == (0 + 4 * round_, trials[0]["theta"], "cart-1")
        points = {tuple(t["theta"].values()) for t in trials}
        assert len(points) == 4 and not points & seen  # distinct, and none asked before
        assert all(_within_bounds(t["theta"]) for t in trials)
        seen |= points
        if round_ == 0:  # the initial point first
            initial = {p["name"]: p["initial"] for p in client.get(f"/api/v1/studies/{study}").json()["parameters"]}
            assert trials[0]["theta"] == pytest.approx(initial)
        # a retried ask (the answer lost on the way) is the same batch: nothing new is stored
        assert _ask(client, study, q=4, robots=ROBOTS) == batch
        for t in trials:
            url = f"/api/v1/studies/{study}/trials/{t['trial_id']}/tell"
            body = {"reward": reward_of(t["theta"]), "request_id": f"tell-{t['trial_id']}"}
            told = client.post(url, json=body)
            assert told.status_code == 200 and told.json()["robot_id"] == t["robot_id"]
            assert client.post(url, json=body).json() == told.json()  # a repeated tell is a no-op
    got = client.get(f"/api/v1/studies/{study}").json()
    assert len(got["trials"]) == 12 and all(t["status"] == "completed" for t in got["trials"])
    assert [t["robot_id"] for t in got["trials"]] == ROBOTS * 3
    assert {t["client_id"] for t in got["trials"]} == {"lab"}
    assert len(got["trust_region"]["history"]) == 12
    rows = client.get(f"/api/v1/studies/{study}/trials.csv").text.splitlines()
    assert rows[0].endswith(",failure_reason,robot_id") and rows[1].endswith(",cart-1")


def test_a_robot_that_told_gets_a_new_trial_the_others_keep_theirs(client):
    study = _study(client)
    first = _ask(client, study, robots=ROBOTS)["trials"]  # q follows the robots
    assert len(first) == 4
    tell = f"/api/v1/studies/{study}/trials/{first[1]['trial_id']}/tell"
    assert client.post(tell, json={"reward": 0.3}).status_code == 200
    again = _ask(client, study, q=4, robots=ROBOTS)["trials"]
    assert [again[i] for i in (0, 2, 3)] == [first[i] for i in (0, 2, 3)]
    assert again[1]["robot_id"] == "cart-2" and again[1]["trial_id"] == 4
    assert again[1]["theta"] not in [t["theta"] for t in first]
    # one robot's ask, as before: the client is the robot, one pending trial of its own
    single = _ask(client, study)
    assert single["robot_id"] == "lab" and [t["trial_id"] for t in single["trials"]] == [single["trial_id"]] == [5]
    assert _ask(client, study)["trial_id"] == 5
    # without robots a batch's robots are named after the client
    named = _ask(client, study, client_id="rig", q=2)["trials"]
    assert [t["robot_id"] for t in named] == ["rig#1", "rig#2"]


def test_the_client_asks_for_its_robots_and_tells_each(served):
    with TuningClient.create_study(served, "cartpole", "lab", seed=6, parameters=PARAMETERS) as client:
        batch = client.ask_batch(ROBOTS[:3])
        assert list(batch) == ROBOTS[:3] and len({tuple(t.theta.values()) for t in batch.values()}) == 3
        assert client.ask_batch(ROBOTS[:3]) == batch  # asked again before a tell: the same trials
        for trial in batch.values():
            client.tell(trial.trial_id, reward_of(trial.theta))
        assert [(t.robot_id, t.client_id, t.status) for t in client.trials()] == [
            (r, "lab", "completed") for r in ROBOTS[:3]
        ]


def test_a_sobol_batch_is_consecutive_sobol_points(client):
    study = _study(client, strategy="sobol", seed=2)
    trials = _ask(client, study, q=4, robots=ROBOTS)["trials"] + _ask(client, study, client_id="more", q=3)["trials"]
    assert trials[0]["theta"]["M"] == 0.5  # the initial point first
    unit = np.array(
        [[(t["theta"][p["name"]] - p["lower"]) / (p["upper"] - p["lower"]) for p in PARAMETERS] for t in trials]
    )
    np.testing.assert_allclose(unit[1:], sobol_batch(0, 6, 3, seed=2), atol=1e-9)


def test_an_optuna_batch_is_distinct_points_around_the_pending_ones(client):
    """Optuna's TPE asked for 4 robots then 3 more: 7 distinct θ, the first the initial point, each
    asked while the earlier ones run (its constant liar)."""
    study = _study(client, strategy="optuna-tpe", seed=2)
    trials = _ask(client, study, q=4, robots=ROBOTS)["trials"] + _ask(client, study, client_id="more", q=3)["trials"]
    assert trials[0]["theta"]["M"] == 0.5 and len({tuple(t["theta"].values()) for t in trials}) == 7
    assert client.get(f"/api/v1/studies/{study}").json()["strategy"] == "optuna-tpe"


@pytest.mark.parametrize(
    ("body", "field", "reason"),
    [
        ({"q": 0}, "q", "greater than or equal to 1"),
        ({"q": 65}, "q", "less than or equal to 64"),
        ({"q": 2.5}, "q", "integer"),
        ({"q": "4"}, "q", "integer"),
        ({"q": 3, "robots": ["a", "b"]}, "robots", "q = 3 needs 3 robots, not 2"),
        ({"robots": ["a", "b", "a"]}, "robots", "named twice: a"),
        ({"robots": []}, "robots", "at least 1 item"),
        ({"robots": [""]}, "robots.0", "at least 1"),  # a character (the id's own rule) or an item
        ({"robots": [f"r{i}" for i in range(65)]}, "q", "less than or equal to 64"),
    ],
)
def test_a_bad_q_or_robot_list_is_a_422_naming_the_field(client, body, field, reason):
    study = _study(client)
    res = client.post(f"/api/v1/studies/{study}/ask", json={"client_id": "lab", **body})
    assert res.status_code == 422, res.text
    errors = res.json()["errors"]
    assert any(e["field"] == field and reason in e["reason"] for e in errors), errors
    assert client.get(f"/api/v1/studies/{study}").json()["trials"] == []  # nothing stored


def test_the_openapi_document_says_what_ask_does(client):
    doc = client.get("/openapi.json").json()
    ask_in = doc["components"]["schemas"]["AskIn"]["properties"]
    assert (ask_in["q"]["minimum"], ask_in["q"]["maximum"], ask_in["q"]["default"]) == (1, 64, 1)
    assert ask_in["robots"]["anyOf"][0]["uniqueItems"] is True
    ask_out = doc["components"]["schemas"]["AskOut"]
    assert {"trial_id", "theta", "robot_id", "trials"} <= set(ask_out["required"])
    assert "robot_id" in doc["components"]["schemas"]["TrialOut"]["required"]
    assert "one GP fit" in doc["paths"]["/api/v1/studies/{study_id}/ask"]["post"]["description"]


def _observed(n: int = 9, dim: int = 3) -> tuple[np.ndarray, np.ndarray]:
    x = np.random.default_rng(1).uniform(size=(n, dim))
    return x, -np.sum((x - 0.4) ** 2, axis=1)


def test_a_batch_is_thompson_samples_of_one_fit_and_its_first_points_are_a_smaller_batch():
    st = TurboSettings(length_init=0.8, n_init=0)
    x, y = _observed()
    state = replay(list(y), 3, st)
    pending = np.full((1, 3), 0.4)
    four = turbo_suggest_batch(x, y, pending, state, st, seed=11, q=4)
    assert four.shape == (4, 3) and len({tuple(p) for p in four}) == 4
    assert np.all((four >= 0) & (four <= 1))
    np.testing.assert_array_equal(turbo_suggest_batch(x, y, pending, state, st, seed=11, q=2), four[:2])
    np.testing.assert_array_equal(turbo_suggest(x, y, pending, state, st, seed=11), four[0])
    # a batch that straddles the end of the design: the design's points, then the GP's
    design = TurboSettings(length_init=0.4, n_init=4)
    x0 = np.full((1, 3), 0.5)
    mixed = turbo_suggest_batch(x0, np.ones(1), np.zeros((0, 3)), replay([1.0], 3, design), design, 3, 6, None, 7)
    design_only = turbo_suggest_batch(x0, np.ones(1), np.zeros((0, 3)), replay([1.0], 3, design), design, 3, 4, None, 7)
    np.testing.assert_array_equal(mixed[:4], design_only)
    assert len({tuple(p) for p in mixed}) == 6


def test_suggestions_draw_from_their_own_generator_not_the_global_rng():
    st = TurboSettings(length_init=0.8, n_init=0)
    x, y = _observed()
    state = replay(list(y), 3, st)
    none = np.zeros((0, 3))
    expected = turbo_suggest_batch(x, y, none, state, st, seed=4, q=3)
    torch.manual_seed(12345)  # whatever the global RNG holds
    np.testing.assert_array_equal(turbo_suggest_batch(x, y, none, state, st, seed=4, q=3), expected)
    results: list[np.ndarray] = []

    def suggest() -> None:
        results.append(turbo_suggest_batch(x, y, none, state, st, seed=4, q=3))

    threads = [threading.Thread(target=suggest) for _ in range(3)]
    for t in threads:  # concurrently, as the precompute thread and a request do
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 3  # every thread suggested (one that raised appends nothing)
    for r in results:
        np.testing.assert_array_equal(r, expected)


def test_trials_from_before_batches_run_on_the_robot_that_asked(database_url):
    from alembic import command
    from alembic.config import Config
    from sqlalchemy import text

    from services.job_store import MIGRATIONS, JobStore, make_engine

    engine = make_engine(database_url)
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0009")  # the schema before robot_id
        conn.execute(
            text(
                "INSERT INTO studies (id, system, parameters, strategy, seed, settings, failure_reward, lease_s,"
                " grace_s, state, created_at, seq) VALUES ('s1', 'cartpole', '[]', 'turbo', 0, '{}', 0.0, 600.0,"
                " 300.0, 'open', CURRENT_TIMESTAMP, 1)"
            )
        )
        conn.execute(
            text(
                "INSERT INTO trials (study_id, number, theta, x, status, client_id, created_at)"
                " VALUES ('s1', 0, '{}', '[]', 'pending', 'old-robot', CURRENT_TIMESTAMP)"
            )
        )
    engine.dispose()
    store = JobStore(database_url)  # migrates to head
    try:
        with store.engine.connect() as conn:
            assert conn.execute(text("SELECT robot_id FROM trials")).scalar_one() == "old-robot"
    finally:
        store.engine.dispose()


def test_the_bench_compares_batches_at_equal_rounds_and_at_equal_episodes():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "batch_tuning", Path(__file__).parents[1] / "bench" / "batch_tuning.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)  # type: ignore[union-attr]
    rewards = {}
    for i in range(5):
        episodes = list(np.linspace(0.5, 0.9, 12) + 0.01 * i)  # the same episode k whatever Q: paired
        rewards[(i, 0, 1)], rewards[(i, 0, 4)] = episodes[:3], episodes
    summary = bench.summarise(rewards, target=0.7)
    four = summary[4]
    equal_episodes = four["minus_reference"]["equal_episodes"]
    assert len(equal_episodes) == 3  # as many as Q = 1 ran: the comparison covers each of them
    assert all(d["mean"] == pytest.approx(0.0) for d in equal_episodes)
    assert [round(d["mean"], 6) for d in four["minus_reference"]["equal_rounds"]] == pytest.approx(
        [np.linspace(0.5, 0.9, 12)[k] - np.linspace(0.5, 0.9, 12)[j] for j, k in ((0, 3), (1, 7), (2, 11))]
    )
    assert summary[1]["reached_share"] == 0.0 and summary[1]["mean_rounds_to_target"] == 4  # never: rounds + 1
    assert four["reached_share"] == 1.0 and four["mean_rounds_to_target"] == 2
