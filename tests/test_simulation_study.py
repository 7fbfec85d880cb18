"""The simulation study's statistics: paired per instance, bootstrap over instances."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location(
    "simulation_study", Path(__file__).resolve().parents[1] / "bench" / "simulation_study.py"
)
study = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(study)  # type: ignore[union-attr]


def _rewards(offset: float, n_instances: int = 6) -> dict:
    rng = np.random.default_rng(0)
    out = {}
    for i in range(n_instances):
        for s in range(3):
            base = list(rng.uniform(0.5, 0.8, size=20))
            base[0] = 0.5  # θ_nom
            out[(i, s, "sobol")] = base
            out[(i, s, "turbo")] = [base[0]] + [y + offset for y in base[1:]]
    return out


def test_a_constant_lead_is_measured_exactly_and_the_interval_is_paired():
    summary = study.summarise(_rewards(0.05), ("turbo", "sobol"))
    for k in (5, 10, 20):
        d = summary["turbo_minus_sobol"][k]
        assert np.allclose([d["mean"], *d["ci95"]], 0.05, atol=1e-12) and d["instances_ahead"] == 6
        assert abs(summary["turbo"]["mean_best"][k] - summary["sobol"]["mean_best"][k] - 0.05) < 1e-12
    assert summary["turbo"]["improved_share"] == summary["sobol"]["improved_share"] == 1.0


def test_the_bootstrap_interval_covers_the_mean_of_noisy_differences():
    rng = np.random.default_rng(1)
    diff = rng.normal(0.02, 0.05, size=100)
    lo, hi = study.paired_bootstrap(diff, rng)
    assert lo < diff.mean() < hi and hi - lo < 4 * 0.05 / np.sqrt(100) * 1.2


def test_a_head_start_is_compared_with_cold_turbo_and_every_other_strategy():
    rewards = _rewards(0.05)
    for (i, s, st), ys in list(rewards.items()):
        if st == "turbo":
            rewards[(i, s, "turbo-nominal")] = [ys[0]] + [y + 0.02 for y in ys[1:]]
    summary = study.summarise(rewards, ("turbo", "sobol", "turbo-nominal"))
    pairs = sorted(k for k in summary if "_minus_" in k)
    assert pairs == ["turbo-nominal_minus_sobol", "turbo-nominal_minus_turbo", "turbo_minus_sobol"]
    assert np.isclose(summary["turbo-nominal_minus_turbo"][20]["mean"], 0.02)
    assert np.isclose(summary["turbo-nominal_minus_sobol"][5]["mean"], 0.07)


def test_the_crash_share_counts_tuning_episodes_and_a_crash_variant_is_compared_with_cold_turbo():
    rewards = _rewards(0.05)
    for (i, s, st), ys in list(rewards.items()):
        if st == "turbo":
            rewards[(i, s, "turbo-budget")] = list(ys)
    # every θ_nom episode crashed (it is no tuning episode); one tuning episode of each turbo study
    crashes = {key: [True] + [k == 3 and key[2] == "turbo" for k in range(1, 20)] for key in rewards}
    summary = study.summarise(rewards, ("turbo", "sobol", "turbo-budget"), crashes)
    assert np.isclose(summary["turbo"]["tuning_crash_share"], 1 / 19)
    # every turbo study crashed once, at episode 3, and never after it
    assert summary["turbo"]["crashed_studies"] == 18 and summary["turbo"]["crash_share_after_first"] == 0.0
    assert summary["sobol"]["tuning_crash_share"] == summary["turbo-budget"]["tuning_crash_share"] == 0.0
    assert np.isclose(summary["turbo-budget_minus_turbo"][20]["mean"], 0.0)
    assert "turbo_minus_turbo-budget" not in summary


def test_the_crash_variants_set_the_budget_or_the_constraint_and_keep_the_other_overrides():
    assert study.variant_settings("turbo-budget", {"n_init": 2}, 3) == {"n_init": 2, "max_crashes": 3}
    assert study.variant_settings("turbo-constraint", {}, 3) == {"crashes": "constraint"}
    assert study.variant_settings("turbo", {"n_init": 2}, 3) == {"n_init": 2}


def test_earlier_runs_csvs_are_pooled_and_a_disagreeing_repeat_is_refused(tmp_path: Path) -> None:
    header = ",".join(study.CSV_HEADER)
    (tmp_path / "a.csv").write_text(f"{header}\n0,0,turbo,0,-0.5,0\n0,0,turbo,1,-0.4,1\n0,0,sobol,0,-0.5,0\n")
    (tmp_path / "b.csv").write_text(f"{header}\n1,0,turbo,1,-0.2,0\n1,0,turbo,0,-0.3,0\n0,0,turbo,1,-0.4,1\n")
    rewards, crashes = study.read_csv([tmp_path / "a.csv", tmp_path / "b.csv"], ("turbo",))
    assert rewards == {(0, 0, "turbo"): [-0.5, -0.4], (1, 0, "turbo"): [-0.3, -0.2]}
    assert crashes == {(0, 0, "turbo"): [False, True], (1, 0, "turbo"): [False, False]}
    (tmp_path / "c.csv").write_text(f"{header}\n0,0,turbo,1,-0.1,0\n")
    with pytest.raises(SystemExit, match="differs"):
        study.read_csv([tmp_path / "a.csv", tmp_path / "c.csv"], ("turbo",))
    with pytest.raises(SystemExit, match="optuna-tpe"):
        study.read_csv([tmp_path / "a.csv"], ("turbo", "optuna-tpe"))
