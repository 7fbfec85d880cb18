"""The tuning engine (both database backends), its HTTP surface, and TuRBO against Sobol."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.job_store import JobStore
from services.service import ServiceSettings, SynthesisService
from services.tuning import TuningEngine
from tests.helpers import STUDY_SPEC, reward_of
from workers.errors import ConflictError, NotFoundError
from workers.systems import get_system
from workers.turbo import (
    TurboSettings,
    initial_state,
    replay,
    sobol_suggest,
    turbo_suggest,
    turbo_suggest_batch,
    update_state,
)


@pytest.fixture
def engine(database_url):
    jobs = JobStore(database_url)
    eng = TuningEngine(jobs)
    yield eng
    eng.close()
    jobs.engine.dispose()


def test_first_trial_is_the_initial_point_and_leases_are_per_client(engine):
    study, _ = engine.create_study(dict(STUDY_SPEC))
    nominal = get_system("cartpole").theta_nominal
    a = engine.ask(study.id, "robot-a")
    np.testing.assert_allclose(list(a.theta.values()), nominal, atol=1e-12)
    assert engine.ask(study.id, "robot-a").number == a.number  # same client, same pending trial
    b = engine.ask(study.id, "robot-b")
    assert b.number != a.number and b.theta != a.theta


def test_tell_is_idempotent_and_conflicts_are_refused(engine):
    study, _ = engine.create_study(dict(STUDY_SPEC))
    t = engine.ask(study.id, "r")
    told = engine.tell(study.id, t.number, 0.5, False, None, "req-1")
    assert told.status == "completed" and told.reward == 0.5
    assert engine.tell(study.id, t.number, 0.5, False, None, None).reward == 0.5  # same value: no-op
    assert engine.tell(study.id, t.number, 0.9, False, None, "req-1").reward == 0.5  # same request id: no-op
    with pytest.raises(ConflictError):
        engine.tell(study.id, t.number, 0.9, False, None, "req-2")
    crash = engine.ask(study.id, "r")
    failed = engine.tell(study.id, crash.number, None, True, "fell over", None)
    assert failed.status == "failed" and failed.reward == -1.0 and failed.failure_reason == "fell over"
    with pytest.raises(NotFoundError):
        engine.tell(study.id, 99, 1.0, False, None, None)
    state = engine.get_study(study.id).turbo_state
    assert state["best_value"] == 0.5 and len(state["history"]) == 2


def _run(engine: TuningEngine, study_id: str, n: int) -> list[dict]:
    thetas = []
    for _ in range(n):
        t = engine.ask(study_id, "r")
        thetas.append(t.theta)
        engine.tell(study_id, t.number, reward_of(t.theta), False, None, None)
    return thetas


def test_same_seed_same_rewards_same_suggestions_even_across_a_restart(engine, database_url):
    a, _ = engine.create_study(dict(STUDY_SPEC))
    b, _ = engine.create_study(dict(STUDY_SPEC))
    first = _run(engine, a.id, 4)
    engine.close()
    restarted = TuningEngine(JobStore(database_url))  # a new process on the same database
    try:
        first += _run(restarted, a.id, 2)
        second = _run(restarted, b.id, 6)
        for x, y in zip(first, second, strict=True):
            assert x == pytest.approx(y, abs=1e-9)
        assert restarted.get_study(a.id).turbo_state == restarted.get_study(b.id).turbo_state
    finally:
        restarted.close()


@pytest.mark.parametrize("strategy", ["optuna-tpe", "optuna-gp"])
def test_an_optuna_strategy_starts_at_the_initial_point_and_repeats_itself(engine, strategy):
    """Optuna's samplers under the service's semantics: trial 0 is θ_nom, the same seed and rewards
    give the same θ sequence, and a crash reaches the sampler as the failure reward."""
    a, _ = engine.create_study({**STUDY_SPEC, "strategy": strategy, "settings": {}})
    b, _ = engine.create_study({**STUDY_SPEC, "strategy": strategy, "settings": {}})
    first, second = _run(engine, a.id, 5), _run(engine, b.id, 5)
    np.testing.assert_allclose(list(first[0].values()), get_system("cartpole").theta_nominal, atol=1e-12)
    for x, y in zip(first, second, strict=True):
        assert x == pytest.approx(y, abs=1e-12)
    assert len({tuple(t.values()) for t in first}) == 5
    crash = engine.ask(a.id, "r")
    assert engine.tell(a.id, crash.number, None, True, "fell over", None).reward == -1.0
    assert engine.ask(a.id, "r").theta != crash.theta


def test_expired_lease_abandons_the_trial_and_grace_decides_a_late_tell(engine):
    study, _ = engine.create_study({**STUDY_SPEC, "lease_s": 0.05, "grace_s": 60.0})
    t = engine.ask(study.id, "slow")
    time.sleep(0.1)
    other = engine.ask(study.id, "fast")  # expires the slow robot's lease
    assert other.number != t.number
    assert next(x for x in engine.trials(study.id) if x.number == t.number).status == "abandoned"
    assert engine.tell(study.id, t.number, 0.1, False, None, None).status == "completed"  # within grace
    strict, _ = engine.create_study({**STUDY_SPEC, "lease_s": 0.05, "grace_s": 0.0})
    late = engine.ask(strict.id, "slow")
    time.sleep(0.1)
    engine.ask(strict.id, "fast")
    with pytest.raises(ConflictError):
        engine.tell(strict.id, late.number, 0.1, False, None, None)


def test_turbo_beats_sobol_on_a_smooth_5d_problem():
    target, weights = np.array([0.3, 0.6, 0.45, 0.7, 0.2]), np.array([1, 3, 2, 5, 1])

    def f(x):
        return -float(np.sum(weights * (x - target) ** 2))

    st = TurboSettings(length_init=0.4)
    for seed in range(3):
        xs, ys = [np.full(5, 0.5)], [f(np.full(5, 0.5))]
        state = update_state(initial_state(5, st), st, ys[0])
        for i in range(24):
            x = turbo_suggest(np.array(xs), np.array(ys), np.zeros((0, 5)), state, st, seed * 100 + i)
            xs.append(x)
            ys.append(f(x))
            state = update_state(state, st, ys[-1])
        sobol = max([ys[0]] + [f(sobol_suggest(i, 5, seed)) for i in range(24)])
        assert max(ys) > sobol


def test_a_flat_start_widens_the_region_and_a_collapse_restarts_it():
    flat = TurboSettings(length_init=0.4, n_init=0, widen_when_flat=True, plateau_reward=0.0)
    state = replay([0.0, -0.2], 5, flat)  # θ_nom and the next failed: the region is the whole box
    assert state.flat and state.length == 1.6 and state.failure_counter == 0
    state = update_state(state, flat, 0.5)  # off the plateau: a fresh region around it
    assert not state.flat and state.length == 0.4 and state.success_counter == 0
    state = update_state(state, flat, 0.0)  # a failure again is TuRBO's failure, not a plateau
    assert not state.flat and state.length == 0.4 and state.failure_counter == 1
    shrinking = replay([0.0] * 11, 5, TurboSettings(length_init=0.4, n_init=0, widen_when_flat=False))
    assert shrinking.length == 0.1  # the paper's rule: two failure streaks of 5 halve it twice
    restarting = TurboSettings(length_init=0.4, n_init=0, failure_tolerance=1, restart_on_collapse=True)
    state = replay([1.0] + [0.0] * 6, 5, restarting)  # 0.4 / 2^6 < L_min = 0.5^7
    assert state.restarts == 1 and state.length == 0.4 and not state.collapsed
    collapsing = replay([1.0] + [0.0] * 6, 5, TurboSettings(length_init=0.4, n_init=0, failure_tolerance=1))
    assert collapsing.collapsed and collapsing.restarts == 0


def test_the_initial_design_fills_the_initial_region_before_the_gp_decides():
    st = TurboSettings(length_init=0.4, n_init=4)
    xs, ys = [np.full(5, 0.5)], [1.0]
    state = replay(ys, 5, st)
    for k in range(4):
        x = turbo_suggest(np.array(xs), np.array(ys), np.zeros((0, 5)), state, st, seed=k, design_seed=7)
        assert np.all(np.abs(x - 0.5) <= 0.2 + 1e-12)
        xs.append(x)
        ys.append(0.0)
        state = update_state(state, st, 0.0)
    assert len({tuple(x) for x in xs}) == 5
    assert state.failure_counter == 0 and state.length == 0.4  # the design moves no counter
    # the design depends on design_seed alone, and a pending point takes the next design point
    again = turbo_suggest(np.array(xs[:1]), np.array(ys[:1]), np.array(xs[1:2]), replay(ys[:1], 5, st), st, 99, None, 7)
    np.testing.assert_allclose(again, xs[2])
    # on a plateau the design spans the whole box, and a reward off it ends the design
    plateau = TurboSettings(length_init=0.4, n_init=4, widen_when_flat=True, plateau_reward=0.0)
    x0, zero = np.full((1, 5), 0.5), np.zeros((0, 5))
    far = [turbo_suggest(x0, np.zeros(1), zero, replay([0.0], 5, plateau), plateau, 0, None, d) for d in range(6)]
    assert np.max(np.abs(np.array(far) - 0.5)) > 0.3  # beyond the initial region's 0.2
    off = replay([0.0, 0.3], 5, plateau)
    xs2 = np.vstack([x0, far[:1]])
    after = turbo_suggest(xs2, np.array([0.0, 0.3]), zero, off, plateau, 1, None, 0)
    design_next = turbo_suggest(x0, np.zeros(1), far[:1], replay([0.0], 5, plateau), plateau, 1, None, 0)
    assert off.length == 0.4 and not np.allclose(after, design_next)


def test_crashes_as_a_constraint_keep_suggestions_out_of_the_crashing_half():
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(14, 2))
    crashed = x[:, 0] > 0.5
    y = np.where(crashed, -1.0, x[:, 0])  # better towards the crashing half: the reward alone would go there
    st = TurboSettings(length_init=1.6, n_init=0, crashes="constraint")
    state = replay(list(y), 2, st)
    picks = [turbo_suggest(x, y, np.zeros((0, 2)), state, st, seed, failed=crashed)[0] for seed in range(4)]
    assert max(picks) < 0.55


def test_the_hyperparameter_fit_is_gpytorchs_marginal_likelihood_and_its_optimum():
    """The GP's hyperparameters are fitted on an analytic marginal likelihood (no autograd): its
    value and gradient are GPyTorch's ExactMarginalLogLikelihood of the same model, and the fit
    lands where BoTorch's fit_gpytorch_mll does."""
    import torch
    from botorch.fit import fit_gpytorch_mll
    from gpytorch.mlls import ExactMarginalLogLikelihood

    import workers.turbo as turbo

    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.uniform(size=(30, 3)))
    y = -((x - 0.4) ** 2).sum(-1, keepdim=True) + 0.01 * torch.as_tensor(rng.normal(size=(30, 1)))
    st = TurboSettings()
    model = turbo._fit_gp(x, y, st)
    parts = [
        model.covar_module.base_kernel.raw_lengthscale,
        model.covar_module.raw_outputscale,
        model.likelihood.noise_covar.raw_noise,
        model.mean_module.raw_constant,
    ]
    fitted = np.concatenate([p.detach().numpy().reshape(-1) for p in parts])
    raw = fitted + rng.normal(scale=0.3, size=fitted.shape)  # away from the optimum: a gradient to check
    with torch.no_grad():
        start = 0
        for p in parts:
            p.copy_(torch.as_tensor(raw[start : start + p.numel()]).reshape(p.shape))
            start += p.numel()
    model.train()
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    loss = -mll(model(*model.train_inputs), model.train_targets)
    loss.backward()
    expected = np.concatenate([p.grad.numpy().reshape(-1) for p in parts])
    value, grad = turbo._neg_mll(raw, x.numpy(), model.train_targets.numpy(), st.noise_min, st.noise_max)
    assert value == pytest.approx(loss.detach().item(), rel=1e-8)
    np.testing.assert_allclose(grad, expected, rtol=1e-6, atol=1e-9)
    fit_gpytorch_mll(mll)  # BoTorch's own fit from there reaches the same optimum
    model.train()  # the marginal likelihood (the fit leaves the model in eval mode)
    with torch.no_grad():
        reference = -mll(model(*model.train_inputs), model.train_targets).item()
    best = turbo._neg_mll(fitted, x.numpy(), model.train_targets.numpy(), st.noise_min, st.noise_max)[0]
    assert best <= reference + 1e-4


def test_a_spent_crash_budget_keeps_suggestions_out_of_the_crashing_half():
    """Crashes enter as their failure reward (the default) until max_crashes of them were told;
    from then on the constraint decides, as crashes = "constraint" would."""
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(14, 2))
    crashed = x[:, 0] > 0.5
    y = np.where(crashed, -1.0, x[:, 0])
    base = TurboSettings(length_init=1.6, n_init=0)
    unspent = TurboSettings(length_init=1.6, n_init=0, max_crashes=int(crashed.sum()) + 1)
    spent = TurboSettings(length_init=1.6, n_init=0, max_crashes=int(crashed.sum()))
    assert not unspent.crash_budget_spent(int(crashed.sum())) and spent.crash_budget_spent(int(crashed.sum()))
    state = replay(list(y), 2, base)
    for seed in range(4):
        args = (x, y, np.zeros((0, 2)), state)
        plain = turbo_suggest(*args, base, seed, failed=crashed)
        np.testing.assert_array_equal(turbo_suggest(*args, unspent, seed, failed=crashed), plain)
        assert turbo_suggest(*args, spent, seed, failed=crashed)[0] < 0.55


def test_a_spent_crash_budget_ends_the_initial_design():
    x = np.array([[0.5, 0.5], [0.9, 0.9]])
    y, crashed = np.array([0.1, -1.0]), np.array([False, True])
    st = TurboSettings(n_init=4, max_crashes=1, widen_when_flat=False)
    state = replay(list(y), 2, st)
    design = turbo_suggest(x, y, np.zeros((0, 2)), state, TurboSettings(n_init=4, widen_when_flat=False), 0)
    after = turbo_suggest(x, y, np.zeros((0, 2)), state, st, 0, failed=crashed)
    assert not np.allclose(after, design)
    np.testing.assert_array_equal(turbo_suggest(x, y, np.zeros((0, 2)), state, st, 0, failed=crashed), after)


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    svc = SynthesisService(ServiceSettings(data_dir=tmp_path_factory.mktemp("tune")), start_scheduler=False)
    with TestClient(create_app(service=svc)) as c:
        yield c
    svc.close()


def test_http_ask_tell_and_errors(client):
    study = client.post("/api/v1/studies", json={"system": "cartpole", "seed": 1, "failure_reward": -1}).json()
    assert len(study["parameters"]) == 5 and study["trust_region"]["length"] == 0.4
    sid = study["id"]
    trial = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "bench-robot"}).json()
    assert set(trial["theta"]) == {"m_add", "M", "C1", "C2", "C3"}
    url = f"/api/v1/studies/{sid}/trials/{trial['trial_id']}/tell"
    bad = client.post(url, content=b'{"reward": NaN}', headers={"content-type": "application/json"})
    assert bad.status_code == 422
    assert client.post(url, json={}).status_code == 422
    assert client.post(url, json={"reward": 1.0, "failed": True}).status_code == 422
    assert client.post(url, json={"reward": 0.7, "request_id": "x"}).status_code == 200
    assert client.post(url, json={"reward": 0.7, "request_id": "x"}).json()["reward"] == 0.7
    assert client.post(url, json={"reward": 0.8}).status_code == 409
    assert client.post(f"/api/v1/studies/{sid}/trials/77/tell", json={"reward": 1}).status_code == 404
    assert client.post("/api/v1/studies/nope/ask", json={"client_id": "r"}).status_code == 404
    bad_params = {"system": "cartpole", "parameters": [{"name": "mass", "lower": 0, "upper": 1}]}
    res = client.post("/api/v1/studies", json=bad_params)
    assert res.status_code == 422 and res.json()["errors"][0]["field"] == "parameters.mass"
    got = client.get(f"/api/v1/studies/{sid}").json()
    assert got["best"]["reward"] == 0.7 and got["trials"][0]["status"] == "completed"
    second = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "other"}).json()
    page = client.get(f"/api/v1/studies/{sid}/trials", params={"limit": 1}).json()
    assert (page["total"], [t["trial_id"] for t in page["items"]]) == (2, [second["trial_id"]])  # newest first
    older = client.get(f"/api/v1/studies/{sid}/trials", params={"limit": 1, "offset": 1}).json()["items"]
    assert older == [got["trials"][0]]
    assert client.get("/api/v1/studies/nope/trials").status_code == 404
    assert client.get(f"/api/v1/studies/{sid}/trials", params={"limit": 0}).status_code == 422
    csv_text = client.get(f"/api/v1/studies/{sid}/trials.csv").text
    assert csv_text.splitlines()[0].startswith("trial_id,status,reward,client_id,m_add")
    assert client.post(f"/api/v1/studies/{sid}/close").json()["state"] == "closed"
    assert client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "r"}).status_code == 409


def test_study_defaults_follow_the_paper_per_system(client):
    cart = client.post("/api/v1/studies", json={"system": "cartpole", "seed": 3}).json()
    assert cart["settings"]["length_init"] == 0.4 and cart["failure_reward"] == 0.0
    wheel = client.post("/api/v1/studies", json={"seed": 3, "system": "wheelbot"}).json()
    assert wheel["settings"]["failure_tolerance"] == 3 and wheel["failure_reward"] == -1.0
    assert [p["name"] for p in wheel["parameters"]][:2] == ["m_WR", "m_B"] and len(wheel["parameters"]) == 11
    for p in wheel["parameters"]:  # the first trial is θ_nom, inside the paper's bounds
        assert p["lower"] < wheel["nominal"][p["name"]] == p["initial"] < p["upper"]
    crash = client.post(f"/api/v1/studies/{wheel['id']}/ask", json={"client_id": "wb"}).json()
    told = client.post(
        f"/api/v1/studies/{wheel['id']}/trials/{crash['trial_id']}/tell",
        json={"failed": True, "reason": "|roll| > 0.8"},
    ).json()
    assert told["status"] == "failed" and told["reward"] == -1.0
    explicit = client.post("/api/v1/studies", json={"system": "wheelbot", "failure_tolerance": 5}).json()
    assert explicit["settings"]["failure_tolerance"] == 5
    assert client.post("/api/v1/studies", json={"system": "segway"}).status_code == 422
    listed = client.get("/api/v1/studies").json()
    assert {cart["id"], wheel["id"]} <= {s["id"] for s in listed["items"]}
    assert next(s for s in listed["items"] if s["id"] == wheel["id"])["failed"] == 1


def test_turbo_settings_of_a_study_are_the_requests_and_steer_its_engine(client):
    body = {"system": "cartpole", "seed": 2, "n_init": 0, "crashes": "constraint", "widen_when_flat": False}
    study = client.post("/api/v1/studies", json={**body, "centre": "mean", "noise_min": 1e-4}).json()
    settings = study["settings"]
    assert (settings["n_init"], settings["crashes"], settings["centre"]) == (0, "constraint", "mean")
    assert settings["noise_min"] == 1e-4 and settings["widen_when_flat"] is False
    assert settings["plateau_reward"] == study["failure_reward"] == 0.0
    # n_init 0: right after the initial point the GP decides, so the region's counters move at once
    sid = study["id"]
    for reward in (0.5, 0.4):
        t = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": "r"}).json()
        client.post(f"/api/v1/studies/{sid}/trials/{t['trial_id']}/tell", json={"reward": reward})
    assert client.get(f"/api/v1/studies/{sid}").json()["trust_region"]["failure_counter"] == 1
    bad = client.post("/api/v1/studies", json={"system": "cartpole", "noise_min": 0.5, "noise_max": 0.1})
    assert bad.status_code == 422 and "noise_max" in bad.text and "noise_min" in bad.text
    assert client.post("/api/v1/studies", json={"system": "cartpole", "crashes": "ignore"}).status_code == 422
    above_default = client.post("/api/v1/studies", json={"system": "cartpole", "noise_min": 0.5})
    assert above_default.status_code == 422 and "noise_max" in above_default.text


def test_a_crash_budget_is_spent_by_told_crashes_and_later_crashes_are_still_recorded(client):
    study = client.post("/api/v1/studies", json={"system": "wheelbot", "seed": 4, "max_crashes": 1}).json()
    sid = study["id"]
    assert study["settings"]["max_crashes"] == 1
    assert study["crash_budget"] == {"max_crashes": 1, "crashes": 0, "left": 1, "spent": False}

    def episode(client_id: str, body: dict) -> dict:
        t = client.post(f"/api/v1/studies/{sid}/ask", json={"client_id": client_id}).json()
        told = client.post(f"/api/v1/studies/{sid}/trials/{t['trial_id']}/tell", json=body)
        assert told.status_code == 200, told.text
        return told.json()

    episode("r", {"reward": -0.2})
    assert client.get(f"/api/v1/studies/{sid}").json()["crash_budget"]["spent"] is False
    episode("r", {"failed": True, "reason": "|roll| > 0.8"})
    got = client.get(f"/api/v1/studies/{sid}").json()
    assert got["crash_budget"] == {"max_crashes": 1, "crashes": 1, "left": 0, "spent": True}
    late = episode("r", {"failed": True, "reason": "fell again"})  # past the budget: still recorded
    assert late["status"] == "failed" and late["reward"] == study["failure_reward"]
    got = client.get(f"/api/v1/studies/{sid}").json()
    assert got["crash_budget"] == {"max_crashes": 1, "crashes": 2, "left": 0, "spent": True}
    assert [t["status"] for t in got["trials"]] == ["completed", "failed", "failed"]
    assert got["trials"][2]["failure_reason"] == "fell again"
    listed = client.get("/api/v1/studies").json()["items"]
    assert next(s for s in listed if s["id"] == sid)["failed"] == 2
    # no budget: none shown; a negative budget, or one on a Sobol study, is refused
    assert client.post("/api/v1/studies", json={"system": "wheelbot"}).json()["crash_budget"] is None
    assert client.post("/api/v1/studies", json={"system": "wheelbot", "max_crashes": -1}).status_code == 422
    sobol = client.post("/api/v1/studies", json={"system": "wheelbot", "strategy": "sobol", "max_crashes": 3})
    assert sobol.status_code == 422 and sobol.json()["errors"][0]["field"] == "max_crashes"


def test_pathwise_samples_are_reproducible_past_the_local_gp_and_with_the_constraint(monkeypatch):
    import workers.turbo as turbo

    monkeypatch.setattr(turbo, "MAX_GP_POINTS", 8)  # 14 observations: a local GP on the 8 nearest
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(14, 2))
    crashed = x[:, 0] > 0.5
    y = np.where(crashed, -1.0, x[:, 0])
    st = TurboSettings(length_init=1.6, n_init=0, crashes="constraint")
    state = replay(list(y), 2, st)
    args = (x, y, np.zeros((0, 2)), state, st, 5)
    batch = turbo.turbo_suggest_batch(*args, 3, failed=crashed)
    np.testing.assert_array_equal(turbo.turbo_suggest_batch(*args, 3, failed=crashed), batch)
    np.testing.assert_array_equal(turbo.turbo_suggest_batch(*args, 1, failed=crashed), batch[:1])
    assert len({tuple(p) for p in batch}) == 3 and np.all((batch >= 0) & (batch <= 1))


def _second_theta(client, study_id: str) -> dict[str, float]:
    """θ_nom's episode told, the θ of the study's second ask."""
    first = client.post(f"/api/v1/studies/{study_id}/ask", json={"client_id": "r"}).json()
    client.post(
        f"/api/v1/studies/{study_id}/trials/{first['trial_id']}/tell", json={"reward": reward_of(first["theta"])}
    )
    return client.post(f"/api/v1/studies/{study_id}/ask", json={"client_id": "r"}).json()["theta"]


def test_a_head_start_goes_where_the_source_was_best_and_is_never_the_studys_own(client):
    """A study warm-started (``residual``) from another study's told trials: its second θ (after θ_nom) goes
    towards where the source did best, where a cold study's goes to its Sobol design; the source
    trials are the study's data, never its trials or its best; the same seed, the same θ."""
    source = client.post("/api/v1/studies", json={"system": "cartpole", "seed": 2}).json()
    params = {p["name"]: p for p in source["parameters"]}
    rng = np.random.default_rng(0)
    for _ in range(16):
        theta = {n: float(rng.uniform(p["lower"], p["upper"])) for n, p in params.items()}
        client.post(f"/api/v1/studies/{source['id']}/trials", json={"theta": theta, "reward": reward_of(theta)})
    best = client.get(f"/api/v1/studies/{source['id']}").json()["best"]["theta"]
    # the residual head start (the kernel one, the default, takes no location from the source)
    body = {"system": "cartpole", "seed": 2, "warm_start": [source["id"]], "head_start": "residual"}
    warm = client.post("/api/v1/studies", json=body).json()
    assert warm["settings"]["head_start"] == "residual" and source["settings"]["head_start"] == "kernel"
    assert (warm["warm_start"], warm["source_trials"], warm["trials"], warm["best"]) == ([source["id"]], 16, [], None)
    cold = client.post("/api/v1/studies", json={"system": "cartpole", "seed": 2}).json()

    def unit(theta: dict) -> np.ndarray:
        return np.array([(theta[n] - p["lower"]) / (p["upper"] - p["lower"]) for n, p in params.items()])

    w, c = _second_theta(client, warm["id"]), _second_theta(client, cold["id"])
    assert np.linalg.norm(unit(w) - unit(best)) < np.linalg.norm(unit(c) - unit(best))
    assert reward_of(w) > reward_of(c)
    again = client.post("/api/v1/studies", json=body).json()
    assert _second_theta(client, again["id"]) == pytest.approx(w, abs=1e-12)
    got = client.get(f"/api/v1/studies/{warm['id']}").json()
    assert [t["trial_id"] for t in got["trials"]] == [0, 1] and got["best"]["trial_id"] == 0
    assert got["trust_region"]["best_value"] == got["trials"][0]["reward"]  # the source is not the study's best
    # the sources are checked: unknown 404; another system, a Sobol study, a repeat, too few trials 422
    assert client.post("/api/v1/studies", json={**body, "warm_start": ["nope"]}).status_code == 404
    for bad in ({"system": "wheelbot"}, {"strategy": "sobol"}, {"warm_start": [source["id"]] * 2}):
        res = client.post("/api/v1/studies", json={**body, **bad})
        assert res.status_code == 422 and res.json()["errors"][0]["field"] == "warm_start", res.json()
    empty = client.post("/api/v1/studies", json={"system": "cartpole"}).json()
    res = client.post("/api/v1/studies", json={**body, "warm_start": [empty["id"]]})
    assert res.status_code == 422 and "a head start needs 2" in res.json()["errors"][0]["reason"]


def test_a_kernel_head_start_takes_the_sources_shape_and_not_its_optimum():
    """``head_start: kernel``: the source's GP shapes the study's (the region is widest where the
    source's reward varies least) but does not pull it to the source's best, as ``residual`` does;
    the same seed, the same points."""
    rng = np.random.default_rng(0)
    xs = rng.uniform(size=(40, 3))
    ys = -(((xs - 0.9) ** 2) * np.array([30.0, 3.0, 0.1])).sum(axis=1)  # best at 0.9; dim 2 hardly matters
    x, y, none = np.full((1, 3), 0.5), np.array([0.0]), np.zeros((0, 3))

    def batch(head_start: str) -> np.ndarray:
        settings = TurboSettings(head_start=head_start)
        return turbo_suggest_batch(x, y, none, initial_state(3, settings), settings, 7, 16, source=(xs, ys))

    kernel, residual = batch("kernel"), batch("residual")
    assert np.linalg.norm(residual.mean(axis=0) - 0.9) < np.linalg.norm(kernel.mean(axis=0) - 0.9)
    spread = np.abs(kernel - 0.5).max(axis=0)
    assert spread[2] > 2 * spread[0]
    np.testing.assert_array_equal(batch("kernel"), kernel)
