"""Campaigns: a system plugin to a validated policy, unattended, through a real ``paampc serve``,
surviving a ``kill -9`` mid-round with no shard or training done twice."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.helpers import free_port, serve, wait_up
from workers.campaign import (
    NOMINAL,
    PROBE,
    SELECTION,
    TEST,
    Evaluation,
    evaluate,
    evaluate_set,
    expert_outcomes,
    instance_thetas,
    joined,
    noise_seeds,
    nominal_noise_seeds,
    selection_score,
    target_checks,
    targets_met,
)
from workers.model_card import load_model_card
from workers.systems import CampaignRecipe, CampaignTargets, get_system


def test_selection_and_test_instances_are_disjoint_and_reproducible():
    system = get_system("cartpole")
    selection, test = instance_thetas(system, 3, SELECTION, 20), instance_thetas(system, 3, TEST, 20)
    assert not any(np.allclose(a, b) for a in selection for b in test)
    np.testing.assert_array_equal(instance_thetas(system, 3, TEST, 5), test[:5])  # a prefix: more instances, same first


def test_the_figures_and_the_targets():
    evaluation = Evaluation((-1.0, -0.5, -0.2), (-0.9, -0.3, -0.2), (True, False, False), (True, True, False), -0.1)
    figures = evaluation.figures()
    assert figures["crash_free"] == pytest.approx(2 / 3) and figures["success_true"] == pytest.approx(2 / 3)
    assert figures["gain"] == pytest.approx(0.1) and figures["gain_low"] <= 0.1 <= figures["gain_high"]
    assert not targets_met(figures, CampaignTargets(crash_free=0.5, success_true=0.5, gain_above=0.05))
    assert targets_met(figures, CampaignTargets(crash_free=0.5, success_true=0.5, gain_above=-1.0))
    assert targets_met(figures, CampaignTargets(crash_free=0.5, success_true=0.5, gain_above=None))
    assert not targets_met(figures, CampaignTargets(crash_free=0.9, success_true=0.5, gain_above=None))


def test_the_selection_ranks_by_the_targets_met_first_and_sees_its_own_nominal_noise():
    """A seed that meets more targets on the selection instances wins over one that is up more
    often; among equals the crash-free share decides. The selection's nominal episodes never run on
    the test's noise (the test's seeds are those of every campaign so far)."""
    targets = CampaignTargets(crash_free=0.9, success_true=0.0, gain_above=0.0, nominal_margin=0.05)
    base = {"success_true": 1.0, "mean_reward_true": -0.2, "expert_nominal_reward": -0.14}
    steady = base | {"crash_free": 1.0, "gain_low": -0.01, "nominal_plant_reward": -0.20}  # misses gain and nominal
    adapts = base | {"crash_free": 0.92, "gain_low": 0.004, "nominal_plant_reward": -0.17}  # meets all four
    assert target_checks(steady, targets) == {"crash_free": True, "success_true": True, "gain": False, "nominal": False}
    assert targets_met(adapts, targets) and not targets_met(steady, targets)
    assert selection_score(adapts, targets) > selection_score(steady, targets)
    assert selection_score(adapts | {"crash_free": 0.95}, targets) > selection_score(adapts, targets)
    free = targets.model_copy(update={"nominal_margin": None})  # paampc train --seeds: no expert episodes
    assert target_checks({k: v for k, v in steady.items() if k != "expert_nominal_reward"}, free)["nominal"]
    assert nominal_noise_seeds(3, TEST, 2) == [[3, NOMINAL, 0, 0], [3, NOMINAL, 1, 0]]
    selection = nominal_noise_seeds(3, SELECTION, 2)
    assert selection == [[3, NOMINAL, SELECTION, 0, 0], [3, NOMINAL, SELECTION, 1, 0]]
    assert not set(map(tuple, selection)) & set(map(tuple, nominal_noise_seeds(3, TEST, 64)))


def test_the_failures_a_probe_finds_are_the_crashes_the_misses_and_the_worst_quarter():
    rewards = (0.9, 0.8, 0.1, 0.7, 0.95, 0.85, 0.6, 0.75)
    crashed = (False, True, False, False, False, False, False, False)
    succeeded = (True, True, False, True, True, True, True, True)
    evaluation = Evaluation(rewards, rewards, crashed, succeeded, 0.9)
    # instance 1 crashed, 2 missed the task (and has the worst reward), 6 is in the worst quarter
    assert evaluation.failures() == [1, 2, 6]


def test_an_evaluation_in_parts_has_the_figures_of_the_whole():
    """The runner splits a set across the cluster's CPUs: the figures, and a probe's failed plants,
    do not depend on the split."""
    from services.campaigns import evaluation_figures, run_evaluation

    model = str(Path(__file__).resolve().parents[1] / "models" / "cartpole")
    whole = [run_evaluation(model, 4, PROBE, 3, 1, 0, 1, 2)]
    parts = [run_evaluation(model, 4, PROBE, 3, 1, part, 2, 2) for part in range(2)]
    assert [len(e.reward_true) for e, _ in parts] == [2, 1] and np.isnan(parts[1][0].nominal_plant_reward)
    a, b = (evaluation_figures(e, "cartpole", 4, PROBE, 3, 1) for e in (whole, parts))
    assert a.pop("seconds") > 0 and b.pop("seconds") > 0
    assert a == b and a["instances"] == 3 and np.isfinite(a["nominal_plant_reward"])


def test_an_evaluation_runs_with_the_robots_noise_seeded_per_plant_and_the_expert_on_the_same():
    """The campaign's episodes carry the system's EpisodeNoise: the same seeds repeat an
    evaluation figure for figure, other seeds change it, and the expert's nominal episode on a
    seed is not its noise-free one (a noise-free wheelbot expert never leaves the upright rest)."""
    card = load_model_card(Path(__file__).resolve().parents[1] / "models" / "cartpole")
    system = get_system("cartpole")
    thetas = instance_thetas(system, 5, TEST, 2)
    noise = noise_seeds(5, TEST, 2)
    noisy = evaluate(card, thetas, noise, noise_seeds(5, NOMINAL, 1))
    assert evaluate(card, thetas, noise, noise_seeds(5, NOMINAL, 1)) == noisy
    assert evaluate(card, thetas, None, noise_seeds(5, NOMINAL, 1)).reward_nominal != noisy.reward_nominal
    assert evaluate(card, thetas, noise_seeds(6, TEST, 2)).reward_true != noisy.reward_true
    assert np.isnan(evaluate(card, thetas[:1], noise[:1]).nominal_plant_reward)
    assert evaluate_set(card, 5, TEST, 2, nominal_episodes=1) == noisy
    (quiet, _), (loud, _) = expert_outcomes("cartpole", [None, None], [None, noise_seeds(5, NOMINAL, 1)[0]])
    assert np.isfinite(quiet) and np.isfinite(loud) and quiet != loud
    # the cartpole's policies are the plain AMPC at the OCP's rate: the structured expert is the MPC
    ((structured, crashed),) = expert_outcomes("cartpole", [None], noise_seeds(5, NOMINAL, 1), structured=True)
    assert structured == pytest.approx(loud, abs=1e-6) and crashed is None  # (the solver's own tolerance)


def test_a_recipe_refuses_policy_runs_in_round_0_and_a_round_without_jobs():
    with pytest.raises(ValueError, match=r"first_samples\.policy"):  # round 0 has no policy to drive runs
        CampaignRecipe.model_validate({"first_samples": {"policy": 100}})
    with pytest.raises(ValueError, match="at least 1 item"):
        CampaignRecipe.model_validate({"round_samples": {}})


def _campaign(api: httpx.Client, campaign_id: str) -> dict:
    res = api.get(f"/api/v1/campaigns/{campaign_id}")
    assert res.status_code == 200, res.text
    return res.json()


def _until(api: httpx.Client, campaign_id: str, done, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        row = _campaign(api, campaign_id)
        if done(row):
            return row
        time.sleep(0.5)
    raise AssertionError(f"campaign {campaign_id} did not get there: {row}")


@pytest.mark.slow
def test_a_pointmass_campaign_reaches_its_targets_through_a_kill_9(tmp_path):
    port = free_port()
    base, db = f"http://127.0.0.1:{port}", f"sqlite:///{tmp_path / 'jobs.db'}"
    proc = serve(tmp_path, port, db)
    api = httpx.Client(base_url=base, timeout=30)
    try:
        wait_up(base, proc)
        bad = api.post("/api/v1/campaigns", json={"system": "pointmass", "budget": {"max_rounds": 0}})
        assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "budget.max_rounds"
        created = api.post("/api/v1/campaigns", json={"system": "pointmass", "seed": 2, "budget": {"max_rounds": 3}})
        assert created.status_code == 201, created.text
        campaign = created.json()
        assert campaign["spec"]["recipe"]["first_samples"] == {
            "task": 300,
            "uniform": 100,
        }  # the plugin's recipe, filled in
        assert campaign["spec"]["targets"]["gain_above"] is None  # and its targets
        # the kill lands while round 0's trainings run: its job is done, its trainings recorded
        mid = _until(api, campaign["id"], lambda c: c["step"] == "train" and "training_ids" in c["rounds"][0], 300)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        proc = serve(tmp_path, port, db)
        wait_up(base, proc)
        row = _until(api, campaign["id"], lambda c: c["state"] not in ("queued", "running"), 900)
        assert row["state"] == "succeeded" and row["stop_reason"] == "targets met", row
        first = row["rounds"][0]
        assert first["training_ids"] == mid["rounds"][0]["training_ids"]  # the step resumed, made nothing new
        test = row["rounds"][-1]["test"]
        assert test["instances"] == 30 and test["crash_free"] >= 0.95 and test["success_true"] >= 0.9
        assert row["best_model_id"] == row["rounds"][-1]["model_id"] and row["core_hours"] > 0
        # what it made are ordinary resources: a job per kind of the round's sampling (round 0: the
        # plugin's task runs and uniform states), k trainings per round, nothing twice
        jobs = api.get("/api/v1/jobs").json()
        trainings = api.get("/api/v1/trainings").json()
        assert first["samples_by_kind"] == {"task": 300, "uniform": 100}
        assert jobs["total"] == sum(len(r["job_ids"]) for r in row["rounds"])
        assert trainings["total"] == 2 * len(row["rounds"])
        for r in row["rounds"]:
            rows = [api.get(f"/api/v1/datasets/{j}").json()["rows"] for j in r["job_ids"]]
            assert sum(rows) == r["samples"]  # no shard committed twice
            assert r["wall_s"] > 0 and r["core_hours"] > 0
        assert api.get(f"/api/v1/models/{row['best_model_id']}").status_code == 200
        listed = api.get("/api/v1/campaigns").json()
        assert [c["id"] for c in listed["items"]] == [campaign["id"]]
        assert api.post(f"/api/v1/campaigns/{campaign['id']}/cancel").status_code == 409  # finished
        shown = subprocess.run(
            [sys.executable, "-m", "api.cli", "campaign", "show", campaign["id"], "--url", base],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert shown.returncode == 0, shown.stderr
        assert (
            "round 0: expert task runs + uniform states, 400 samples" in shown.stdout
            and "succeeded: targets met" in shown.stdout
        )
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


def test_a_campaign_flag_out_of_range_exits_2_before_any_request():
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "api.cli",
            "campaign",
            "start",
            "--system",
            "cartpole",
            "--seeds",
            "0",
            "--url",
            "http://127.0.0.1:9",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "--seeds: Input should be greater than or equal to 1" in res.stderr


@pytest.mark.slow
def test_a_later_round_probes_its_model_and_focuses_its_task_runs_on_the_plants_it_failed(tmp_path):
    """bench/campaign.py on the point mass, held to two rounds by a target it cannot meet: round 1
    runs the best model on fresh probe plants first, then labels along its task runs (a share of
    them on the probe's failed plants) and its runs from random states (DAgger), and trains from
    that model."""
    root = Path(__file__).resolve().parents[1]
    res = subprocess.run(
        [sys.executable, str(root / "bench" / "campaign.py"), "--system", "pointmass", "--plugins",
         str(root / "tests" / "plugins"), "--max-rounds", "2", "--gain-above", "0.5", "--data-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=900, cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    rounds = [json.loads(line) for line in res.stdout.splitlines() if line.startswith('{"round"')]
    end = json.loads(res.stdout.splitlines()[-1])
    assert end["state"] == "stopped" and end["stop_reason"] == "2 rounds" and len(rounds) == 2
    assert rounds[0]["samples"] == {"task": 300, "uniform": 100} and rounds[0]["probe"] == {}
    assert rounds[1]["samples"] == {"task": 100, "policy": 100}
    assert rounds[1]["probe"]["instances"] == 10
    with sqlite3.connect(tmp_path / "paampc.db") as db:
        (row,) = db.execute("SELECT rounds FROM campaigns").fetchone()
        probe = json.loads(row)[1]["probe"]
        jobs = dict(db.execute("SELECT sampling, focus_plants FROM jobs WHERE policy_model IS NOT NULL").fetchall())
        options = {tid: json.loads(o) for tid, o in db.execute("SELECT id, options FROM trainings")}
    # round 1's trainings start from round 0's chosen model, for a quarter of the epochs (150)
    first, later = json.loads(row)
    assert first["init_model_id"] is None and later["init_model_id"] in first["model_ids"]
    for tid in later["training_ids"]:
        assert (options[tid]["init_model_id"], options[tid]["epochs"]) == (later["init_model_id"], 38)
    assert all(options[tid]["epochs"] == 150 for tid in first["training_ids"])
    assert set(jobs) == {"task", "policy"}  # both of round 1's kinds driven by the best model
    assert probe["failed_plants"] and json.loads(jobs["task"]) == probe["failed_plants"]
    assert json.loads(jobs["policy"]) == []  # the focus is the task runs'


def test_the_expert_reference_script_measures_the_nominal_plant_as_a_campaign_does(tmp_path):
    root = Path(__file__).resolve().parents[1]
    script, out = [sys.executable, str(root / "scripts" / "expert-reference.py")], tmp_path / "nominal.json"
    args = ["--system", "cartpole", "--seed", "5", "--episodes", "1", "--workers", "1"]
    model = str(root / "models" / "cartpole")
    done = subprocess.run([*script, *args, "--model", model, "--json", str(out)], timeout=300)
    assert done.returncode == 0
    figures = json.loads(out.read_text())
    card = load_model_card(root / "models" / "cartpole")
    want = evaluate(card, np.zeros((0, 0)), [], noise_seeds(5, NOMINAL, 1)).nominal_plant_reward
    assert figures[model]["rewards"] == [want]
    assert len(figures["expert in the structure"]["rewards"]) == 1
    wheelbot = str(root / "models" / "wheelbot")
    wrong = subprocess.run([*script, *args, "--model", wheelbot], capture_output=True, text=True, timeout=300)
    assert wrong.returncode == 2 and "is a wheelbot model, not cartpole" in wrong.stderr


def test_compare_models_reports_a_campaigns_test_evaluation(tmp_path):
    root = Path(__file__).resolve().parents[1]
    model, out = str(root / "models" / "cartpole"), tmp_path / "figures.json"
    script = [sys.executable, str(root / "scripts" / "compare-models.py"), "--seed", "5", "--instances", "3"]
    done = subprocess.run([*script, "--workers", "2", model, "--expert", "--json", str(out)], timeout=600)
    assert done.returncode == 0
    got = json.loads(out.read_text())
    card = load_model_card(model)
    want = joined([evaluate_set(card, 5, TEST, 3, None, part, 2, 2) for part in range(2)]).figures(5)
    assert {k: v for k, v in got[model].items() if k != "crashes"} == pytest.approx(want)
    assert got["expert"]["plants"] == sorted(int(i) for i in got[model]["crashes"])
    wrong = subprocess.run([*script, "--nominal-episodes", "0", model], capture_output=True, text=True, timeout=300)
    assert wrong.returncode == 2 and "at least 1" in wrong.stderr
