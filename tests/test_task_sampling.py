"""Task sampling: the samples are the states the expert (or a driving policy) sees through the
system's own episode task, each solve continued from the step before, and a retried shard
reproduces its rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from workers.errors import InvalidInputError
from workers.job import JobSpec
from workers.model_card import load_model_card
from workers.mpc import MpcPolicy
from workers.plant import Plant
from workers.policy import AmpcPolicy
from workers.sample import WORSE_OPTIMUM_TOL, sample_rng, solve_sample
from workers.shard import cached_ocp, run_shard
from workers.systems import get_system
from workers.task_sampling import NOMINAL_SHARE, TOLD_TRUE_SHARE, crash_phase

CARTPOLE_MODEL = Path(__file__).resolve().parents[1] / "models" / "cartpole"


@pytest.fixture(scope="module")
def cartpole_task():
    spec = JobSpec("cartpole", 30, shard_size=30, seed=5, sampling="task", check_fraction=0.2)
    return spec, *run_shard(spec.shard("t", 0))


def test_samples_are_the_states_the_expert_sees_along_the_task(cartpole_task):
    spec, table, _ = cartpole_task
    system, ocp = get_system("cartpole"), cached_ocp("cartpole")
    # the episode replayed by hand from the shard's first sample: its plant, noise and MPC seed
    rng = sample_rng(spec.seed, 0)
    theta = system.theta_nominal if rng.random() < NOMINAL_SHARE else system.random_instance(rng)
    expert = MpcPolicy(ocp, seed=int(rng.integers(0, 2**31 - 1)))
    rng.integers(0, 2**63 - 1)  # the finite-difference checks' generator
    seen: list[np.ndarray] = []

    def recording(state: np.ndarray) -> np.ndarray:
        seen.append(state.copy())
        return expert(state)

    task = system.task()
    task.run(Plant(system, theta), recording, duration_s=30 * ocp.settings.dt, noise=system.episode_noise, rng=rng)
    x0 = table.column("x0").combine_chunks().to_numpy_ndarray()
    np.testing.assert_allclose(x0, np.array(seen), atol=1e-9)


def test_solves_are_continued_and_checked_against_the_multistart(cartpole_task):
    _, table, summary = cartpole_task
    continued = table.column("continued").to_pylist()
    assert not continued[0] and sum(continued) >= 25  # the first solve of an episode is a multi-start
    starts = table.column("starts_used").to_pylist()
    assert all(s == 1 for s, c in zip(starts, continued, strict=True) if c)
    ms = table.column("multistart_cost").to_pylist()
    checked = [i for i, c in enumerate(ms) if c is not None]
    assert checked and all(continued[i] for i in checked)
    assert summary.extra["continued"] == sum(continued)
    assert summary.extra["multistart_checked"] == len(checked)
    assert 0 <= summary.extra["worse_optimum"] <= len(checked)
    # a continued label is a converged optimum: the multi-start from the same state finds none
    # that is lower by more than its agreement tolerance, or the row counts as a worse optimum
    cost = table.column("cost").to_pylist()
    worse = sum(cost[i] - ms[i] > WORSE_OPTIMUM_TOL * max(1.0, abs(ms[i])) for i in checked)
    assert worse == summary.extra["worse_optimum"]


def ocp_tol(cost: float) -> float:
    return cached_ocp("cartpole").settings.agree_tol * max(1.0, abs(cost))


def test_a_continued_label_equals_the_multistart_label_at_the_same_optimum(cartpole_task):
    _, table, _ = cartpole_task
    ocp = cached_ocp("cartpole")
    x0 = table.column("x0").combine_chunks().to_numpy_ndarray()
    u0, g0 = table.column("u0").to_pylist(), table.column("du0_dtheta").to_pylist()
    continued = table.column("continued").to_pylist()
    k = next(i for i in range(10, len(g0)) if g0[i] is not None and continued[i])
    fresh = solve_sample(ocp, x0[k], seed=0)
    if abs(fresh.cost - table.column("cost")[k].as_py()) > ocp_tol(fresh.cost):
        pytest.skip("the multi-start found another optimum at this state")
    np.testing.assert_allclose(fresh.u_opt[0], u0[k], atol=1e-5)
    np.testing.assert_allclose(fresh.du_dtheta[0].ravel(), g0[k], rtol=1e-4, atol=1e-5)


def test_a_retried_shard_reproduces_its_rows(cartpole_task):
    spec, table, _ = cartpole_task
    again, _ = run_shard(spec.shard("t", 0))
    for name in ("x0", "u0", "du0_dx0", "continued", "multistart_cost"):
        assert again.column(name).to_pylist() == table.column(name).to_pylist(), name


def test_dagger_along_the_task_labels_the_states_the_policy_sees():
    spec = JobSpec(
        "cartpole", 12, shard_size=12, seed=2, sampling="task", policy_model=str(CARTPOLE_MODEL), check_fraction=0.0
    )
    spec.validate()
    table, summary = run_shard(spec.shard("d", 0))
    assert table.num_rows == 12 and summary.status_counts["ok"] >= 10
    system = get_system("cartpole")
    card = load_model_card(CARTPOLE_MODEL, "cartpole")
    every = max(1, round(cached_ocp("cartpole").settings.dt / card.control_dt))
    rng = sample_rng(spec.seed, 0)
    theta = system.theta_nominal if rng.random() < NOMINAL_SHARE else system.random_instance(rng)
    told = theta if rng.random() < TOLD_TRUE_SHARE else None
    rng.integers(0, 2**31 - 1), rng.integers(0, 2**63 - 1)  # the expert's seed, the checks' generator
    policy, seen = AmpcPolicy(card), []

    def recording(state: np.ndarray) -> np.ndarray:
        seen.append(state.copy())
        return policy(state, told)

    task = system.task()
    plant = Plant(system, theta, card.control_dt)
    task.run(plant, recording, duration_s=12 * every * card.control_dt, noise=system.episode_noise, rng=rng)
    x0 = table.column("x0").combine_chunks().to_numpy_ndarray()
    np.testing.assert_allclose(x0, np.array(seen[::every][:12]), atol=1e-9)


def test_policy_model_only_with_policy_or_task_sampling():
    JobSpec("cartpole", 4, sampling="task", policy_model=str(CARTPOLE_MODEL)).validate()
    with pytest.raises(InvalidInputError, match="only with sampling policy or task") as err:
        JobSpec("cartpole", 4, sampling="closed_loop", policy_model=str(CARTPOLE_MODEL)).validate()
    assert err.value.field == "policy_model"


def test_short_episodes_start_just_before_a_setpoint_change():
    """rollout_steps shorter than the task: each episode begins 0.1 s before one of the task's
    setpoint steps (a wheelbot turn), at rest at the setpoint before it."""
    spec = JobSpec("wheelbot", 20, shard_size=20, seed=4, sampling="task", rollout_steps=10, check_fraction=0.0)
    table, summary = run_shard(spec.shard("w", 0))
    assert table.num_rows == 20 and summary.status_counts["ok"] >= 15
    yaw_error = table.column("x0").combine_chunks().to_numpy_ndarray()[:, 0]
    lead = round(0.1 / cached_ocp("wheelbot").settings.dt)
    for first in (0, 10):  # two episodes of 10 samples
        assert np.all(np.abs(yaw_error[first : first + lead]) < 0.1)  # settled at the old setpoint
        # the step (the setpoint holds up to the change itself): a 90° yaw error
        assert abs(abs(yaw_error[first + lead + 1]) - np.pi / 2) < 0.1


def test_a_share_of_whole_episodes_among_the_short_ones():
    """whole_task_share 1 with short rollout_steps: every episode runs the task from its start
    (no yaw step within its first 0.4 s), where the short ones start at a turn (the test above)."""
    spec = JobSpec(
        "wheelbot",
        20,
        shard_size=20,
        seed=4,
        sampling="task",
        rollout_steps=10,
        whole_task_share=1.0,
        check_fraction=0.0,
    )
    table, summary = run_shard(spec.shard("w", 0))
    assert table.num_rows == 20 and summary.status_counts["ok"] >= 15
    assert JobSpec.from_json(spec.to_json()) == spec and spec.to_json()["whole_task_share"] == 1.0
    yaw_error = table.column("x0").combine_chunks().to_numpy_ndarray()[:, 0]
    assert np.all(np.abs(yaw_error) < 0.1)  # one episode, still before the task's first turn at 5 s


def test_focused_episodes_run_on_the_given_plants():
    """A campaign's later round runs a share of its task episodes on the plants where its last model
    failed: with the whole share on one plant, the rows are the expert's states on that plant."""
    system, ocp = get_system("cartpole"), cached_ocp("cartpole")
    focus = tuple(float(v) for v in system.random_instance(np.random.default_rng(99)))
    spec = JobSpec(
        "cartpole", 6, shard_size=6, seed=3, sampling="task", check_fraction=0.0, focus_plants=(focus,), focus_share=1.0
    )
    spec.validate()
    table, _ = run_shard(spec.shard("f", 0))
    rng = sample_rng(spec.seed, 0)
    rng.random(), rng.integers(1)  # the focus draw, the plant's index
    expert = MpcPolicy(ocp, seed=int(rng.integers(0, 2**31 - 1)))
    rng.integers(0, 2**63 - 1)
    seen: list[np.ndarray] = []

    def recording(state: np.ndarray) -> np.ndarray:
        seen.append(state.copy())
        return expert(state)

    plant = Plant(system, np.array(focus))
    system.task().run(plant, recording, duration_s=6 * ocp.settings.dt, noise=system.episode_noise, rng=rng)
    np.testing.assert_allclose(table.column("x0").combine_chunks().to_numpy_ndarray(), np.array(seen), atol=1e-9)
    with pytest.raises(InvalidInputError, match="5 parameters") as err:
        JobSpec("cartpole", 4, sampling="task", focus_plants=((1.0, 2.0),), focus_share=0.5).validate()
    assert err.value.field == "focus_plants"


def test_a_focused_episode_runs_through_the_phase_where_the_model_crashed():
    """A focus plant with a crash time: its episode starts just before the setpoint change before
    that time and runs past it in one piece (short episodes of rollout_steps would start again at
    a turn every 10 samples)."""
    system = get_system("wheelbot")
    task = system.task()
    assert crash_phase(task, 9.5) == pytest.approx((4.9, 5.6))
    assert crash_phase(task, 3.0) == pytest.approx((0.0, 4.0))  # before the first turn: from the start
    assert crash_phase(task, 21.5) == pytest.approx((19.9, 2.1))  # cut at the task's end
    plant = tuple(float(v) for v in system.theta_nominal)
    spec = JobSpec(
        "wheelbot",
        20,
        shard_size=20,
        seed=4,
        sampling="task",
        rollout_steps=10,
        check_fraction=0.0,
        focus_plants=(plant, plant),
        focus_share=1.0,
        focus_crash_s=(9.5, 9.5),
    )
    spec.validate()
    assert JobSpec.from_json(spec.to_json()) == spec
    table, summary = run_shard(spec.shard("w", 0))
    assert table.num_rows == 20 and summary.status_counts["ok"] >= 15
    yaw_error = np.abs(table.column("x0").combine_chunks().to_numpy_ndarray()[:, 0])
    lead = round(0.1 / cached_ocp("wheelbot").settings.dt)
    assert np.all(yaw_error[:lead] < 0.1) and abs(yaw_error[lead + 1] - np.pi / 2) < 0.1  # the turn at 5 s
    assert np.all(yaw_error[10:] > 0.3)  # still turning: one episode, not a fresh one at sample 10
    for crash_s, why in (((9.5,), "one entry per focus plant"), ((9.5, 30.0), "within the task's 22 s")):
        with pytest.raises(InvalidInputError, match=why) as err:
            JobSpec("wheelbot", 4, sampling="task", focus_plants=(plant, plant), focus_crash_s=crash_s).validate()
        assert err.value.field == "focus_crash_s"
    JobSpec("wheelbot", 4, sampling="task", focus_plants=(plant, plant), focus_crash_s=(None, 9.5)).validate()
