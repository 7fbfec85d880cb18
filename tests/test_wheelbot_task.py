"""The wheelbot's fine-tuning task: the paper's reward on hand-made trajectories, the setpoint
schedule, and a simulated robot that runs a wheelbot model through it."""

from __future__ import annotations

import numpy as np
import pytest

from workers.model_card import ModelCard, Network, Normalisation
from workers.policy import AmpcPolicy
from workers.robot_sim import SimulatedRobot
from workers.systems import get_system
from workers.systems.wheelbot import (
    episode_reward,
    paper_reward,
    reference_state,
    settled_yaw_error,
    yaw_reference,
)
from workers.training import ValidationSettings, validate_closed_loop
from workers.training.structure import system_card

K = 1100  # 22 s at 20 ms


@pytest.fixture(scope="module")
def wheelbot():
    return get_system("wheelbot")


def _references() -> np.ndarray:
    return np.array([reference_state(k * 0.02) for k in range(K + 1)])


def test_setpoints_are_the_robots_sequence_of_four_90_degree_steps():
    times = np.array([0.0, 5.0, 5.02, 10.0, 10.02, 15.0, 15.02, 20.0, 20.02, 22.0])
    expected = [0, 0, np.pi / 2, np.pi / 2, 0, 0, -np.pi / 2, -np.pi / 2, 0, 0]
    np.testing.assert_array_equal([yaw_reference(t) for t in times], expected)
    refs = _references()
    assert np.count_nonzero(np.diff(refs[:, 0])) == 4 and np.all(refs[:, 1:] == 0)


def _bounded(r: float) -> float:
    return r / (1 - r)


def test_reward_of_hand_made_trajectories():
    refs = _references()
    perfect = refs.copy()
    assert episode_reward(perfect, refs) == paper_reward(perfect, refs) == 0.0
    offset = refs.copy()
    offset[:, 0] += 0.1  # yaw 0.1 rad off all the time
    offset[:, 2] = 0.2  # pitch 0.2 rad
    offset[:, 6] = -1.0  # the drive wheel one radian back
    r_offset = -(1.0 * 0.01 + 0.01 * 0.04 + 0.1 * 1.0)
    assert paper_reward(offset, refs) == pytest.approx(r_offset, rel=1e-12)
    assert episode_reward(offset, refs) == pytest.approx(_bounded(r_offset), rel=1e-12)
    late = refs.copy()
    late[1:, 0] = 0.0  # never turns: |ψ − ψ_ref| = π/2 in 500 of the 1100 steps
    r_late = -((np.pi / 2) ** 2) * 500 / 1100
    assert paper_reward(late, refs) == pytest.approx(r_late, rel=1e-12)
    assert episode_reward(late, refs) == pytest.approx(_bounded(r_late), rel=1e-12)
    for angle in (1, 2):
        crash = perfect.copy()
        crash[700, angle] = -0.81
        assert episode_reward(crash, refs) == -1.0
    roll_only = perfect.copy()
    roll_only[1:, 1] = 0.79  # leaning hard but within the crash limit
    assert episode_reward(roll_only, refs) == pytest.approx(_bounded(-0.001 * 0.79**2), rel=1e-12)
    assert settled_yaw_error(offset, refs, 0.02) == pytest.approx(0.1)
    assert settled_yaw_error(late, refs, 0.02) == pytest.approx((np.pi / 2) * 2 / 5)


def test_a_crash_ranks_below_every_run_that_stays_up():
    """The paper's R is unbounded below: a robot that balances without turning (R = −1.12 here)
    or spins (yaw 10 rad off) would score below the crash's −1. The bounded reward keeps the
    order of the runs that stay up and puts every one of them above a crash."""
    refs = _references()
    runs = []
    for yaw_error in (0.0, 0.3, 1.0, np.pi / 2, 10.0, 100.0, 1e4):
        run = refs.copy()
        run[1:, 0] += yaw_error
        runs.append(run)
    papers = [paper_reward(r, refs) for r in runs]
    rewards = [episode_reward(r, refs) for r in runs]
    assert papers[-3] < -1.0  # R alone ranks a 10 rad yaw error below a crash
    assert all(np.diff(papers) < 0) and all(np.diff(rewards) < 0)  # the same order
    assert all(-1.0 < r <= 0.0 for r in rewards)
    # the paper's runs keep rewards close to their R
    assert _bounded(-0.2) == pytest.approx(-0.1667, abs=1e-4) and _bounded(-0.1) == pytest.approx(-0.0909, abs=1e-4)


def _lqr_model(wheelbot) -> ModelCard:
    """A model card whose action network is the linear balancing LQR u = −K x and whose
    sensitivity network is zero: the robot balances but cannot turn."""
    _, gain = wheelbot.lqr
    k_full = np.zeros((2, 10))
    k_full[:, wheelbot.balance_states] = gain
    nt = wheelbot.n_theta
    return system_card(
        wheelbot,
        0.02,
        Normalisation(np.zeros(10), np.ones(10), np.zeros(2), np.ones(2), np.zeros(2 * nt), np.ones(2 * nt)),
        Network("tanh", (-k_full,), (np.zeros(2),)),
        Network("tanh", (np.zeros((2 * nt, 10)),), (np.zeros(2 * nt),)),
    )


def test_simulated_wheelbot_runs_the_task_and_crash_scores_minus_one(wheelbot):
    policy = AmpcPolicy(_lqr_model(wheelbot))
    robot = SimulatedRobot(policy, instance_seed=None, duration_s=11.0)
    assert robot.duration_s == 11.0 and SimulatedRobot(policy).duration_s == 22.0
    result = robot.run({})
    assert not result.crashed
    # balanced through the first two windows without turning: yaw error π/2 over (5, 10] s
    assert result.reward == pytest.approx(_bounded(-((np.pi / 2) ** 2) * 250 / 550), rel=0.02)
    assert result.reward > -1.0
    tilted = get_system("wheelbot").task().run(robot.plant, lambda s: np.array([0.35, 0.35]), duration_s=5.0)
    assert tilted.stopped and get_system("wheelbot").task().outcome(tilted).reward == -1.0
    assert tilted.states.shape[0] < 250  # stopped at the crash, not simulated on
    upright = get_system("wheelbot").task().metrics(tilted)["upright_s"]
    assert upright == pytest.approx((tilted.states.shape[0] - 1) * 0.02) and upright < 5.0
    report = validate_closed_loop(policy.card, ValidationSettings(instances=1, random_states=0, duration_s=6.0))
    assert report["nominal_upright"]["success_rate"] == 0.0  # it never reaches the +π/2 setpoint
    assert report["nominal_upright"]["mean_settled_yaw_error"] > 0.5
    assert report["nominal_upright"]["mean_upright_s"] == pytest.approx(6.0)  # no crash: the whole episode
    paper = report["nominal_upright"]["mean_paper_reward"]  # the unbounded R, reported beside the reward
    assert report["nominal_upright"]["mean_reward"] == pytest.approx(_bounded(paper), rel=1e-12) and paper < 0
    assert report["instances_theta_true"]["episodes"] == 1


def test_the_compiled_rk4_plant_agrees_with_tight_cvodes_along_the_task(wheelbot):
    """The plant every episode runs on (RK4 at 0.5 ms, compiled) against CVODES at rtol 1e-12,
    one control step at a time from the states of an LQR run through the task on a random
    instance, turning and not: within 1e-6 per state (the plugin's stated accuracy)."""
    from workers.plant import Plant, _jit_rk4_substep, cvodes_step
    from workers.systems.wheelbot import CONTROL_PERIOD

    # compiled (not the interpreted fallback), once per process whichever instance asks
    compiled = _jit_rk4_substep(wheelbot, CONTROL_PERIOD / 12)
    assert (
        compiled.name() == "wheelbot_rk4_jit"
        and _jit_rk4_substep(get_system("wheelbot"), CONTROL_PERIOD / 12) is compiled
    )

    theta = wheelbot.random_instance(np.random.default_rng(4))
    plant = Plant(wheelbot, theta, control_dt=CONTROL_PERIOD)
    task = wheelbot.task()
    ep = task.run(
        plant, wheelbot.deployed_lqr_input, duration_s=6.0, noise=wheelbot.episode_noise, rng=np.random.default_rng(0)
    )
    assert not task.outcome(ep).crashed
    exact = cvodes_step(wheelbot, CONTROL_PERIOD, rtol=1e-12, atol=1e-13)
    rng = np.random.default_rng(1)
    for k in rng.choice(len(ep.inputs), size=60, replace=False):
        u = ep.inputs[k] + rng.uniform(-0.1, 0.1, size=2)  # and torques of a turn
        want = np.asarray(exact(ep.states[k], u, plant.theta)).ravel()
        np.testing.assert_allclose(plant.step(ep.states[k], u), want, rtol=0, atol=1e-6)
