"""Closed-loop and policy (DAgger) sampling: every state of a run is the plant's step from the
previous sample under the MPC's input, or the driving policy's, plus the sample's own noise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from workers.errors import InvalidInputError
from workers.job import JobSpec, closed_loop_noise
from workers.model_card import load_model_card
from workers.plant import Plant
from workers.policy import AmpcPolicy
from workers.sample import sample_rng
from workers.shard import run_shard
from workers.systems import get_system

CARTPOLE_MODEL = Path(__file__).resolve().parents[1] / "models" / "cartpole"


def _next_state(system, spec: JobSpec, k: int, x_prev: np.ndarray, u_run: np.ndarray) -> np.ndarray:
    rng = sample_rng(spec.seed, k)
    spec.sampling_region(system).sample(rng)  # the draw a fresh run would have used
    u = np.clip(u_run + rng.normal(0.0, closed_loop_noise(system), size=system.nu), system.u_min, system.u_max)
    x = Plant(system, control_dt=system.ocp_settings.dt).step(x_prev, u)
    for a in system.angle_states:
        x[a] = (x[a] + np.pi) % (2 * np.pi) - np.pi
    return x


@pytest.mark.parametrize("mode", ["closed_loop", "policy"])
def test_runs_follow_the_plant_under_the_driving_input(mode):
    system = get_system("cartpole")
    model = str(CARTPOLE_MODEL) if mode == "policy" else None
    spec = JobSpec("cartpole", 4, seed=3, sampling=mode, rollout_steps=3, policy_model=model, check_fraction=0.0)
    table, _ = run_shard(spec.shard("s", 0))
    x0 = table.column("x0").combine_chunks().to_numpy_ndarray()
    u = table.column("u_opt").combine_chunks().to_numpy_ndarray()[:, 0, :]
    policy = AmpcPolicy(load_model_card(CARTPOLE_MODEL, "cartpole"))
    for k in (1, 2):
        driver = policy(x0[k - 1], None) if mode == "policy" else u[k - 1]
        np.testing.assert_allclose(x0[k], _next_state(system, spec, k, x0[k - 1], driver), atol=1e-12)
    # the fourth sample starts a fresh run: a state of the region, not a step of the third
    rng = sample_rng(spec.seed, 3)
    np.testing.assert_array_equal(x0[3], spec.sampling_region(system).sample(rng))


def test_policy_sampling_needs_a_model_of_the_same_system(tmp_path):
    with pytest.raises(InvalidInputError) as err:
        JobSpec("cartpole", 4, shard_size=2, sampling="policy").validate()
    assert err.value.field == "policy_model"
    with pytest.raises(InvalidInputError, match="cannot read a model"):
        JobSpec("cartpole", 4, shard_size=2, sampling="policy", policy_model=str(tmp_path)).validate()
    with pytest.raises(InvalidInputError, match="cartpole model, not wheelbot"):
        JobSpec("wheelbot", 4, shard_size=2, sampling="policy", policy_model=str(CARTPOLE_MODEL)).validate()
    with pytest.raises(InvalidInputError, match="only with sampling policy or task"):
        JobSpec("cartpole", 4, shard_size=2, policy_model=str(CARTPOLE_MODEL)).validate()


def test_warm_started_runs_continue_each_solve_from_the_one_before():
    spec = JobSpec("cartpole", 6, seed=3, sampling="closed_loop", rollout_steps=3, warm_start=True, check_fraction=1.0)
    table, summary = run_shard(spec.shard("w", 0))
    continued = table.column("continued").to_pylist()
    assert continued[0] is False and continued[3] is False  # a run's first state: the multi-start
    assert table.column("starts_used").to_pylist()[1] == 1
    assert summary.extra["continued"] == sum(continued) >= 2
    assert summary.extra["multistart_checked"] >= 1  # every continued ok sample is checked here
    cold, _ = run_shard(JobSpec("cartpole", 6, seed=3, sampling="closed_loop", rollout_steps=3).shard("c", 0))
    assert not any(cold.column("continued").to_pylist())
