"""A simulated robot's randomness: seeded per episode, reproducible, and off on request."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from api.client import load_policy
from workers.episode import EpisodeNoise
from workers.robot_sim import SimulatedRobot
from workers.systems import get_system

MODEL = Path(__file__).resolve().parents[1] / "models" / "cartpole"


@pytest.fixture(scope="module")
def policy():
    return load_policy(MODEL)


def test_noisy_episodes_are_reproducible_per_seed_and_differ_between_seeds(policy):
    robot = SimulatedRobot(policy, instance_seed=10_001, duration_s=20.0)
    theta = policy.theta_nominal
    first, again, other = robot.run(theta, seed=5), robot.run(theta, seed=5), robot.run(theta, seed=6)
    assert first == again
    assert first.reward != other.reward
    # without a seed the robot draws its episodes in order: a fresh robot repeats the sequence
    a, b = SimulatedRobot(policy, instance_seed=10_001), SimulatedRobot(policy, instance_seed=10_001)
    assert [a.run(theta).reward for _ in range(3)] == [b.run(theta).reward for _ in range(3)]
    assert len({a.run(theta).reward for _ in range(3)}) == 3


def test_noise_off_is_the_deterministic_task(policy):
    robot = SimulatedRobot(policy, instance_seed=10_001, noisy=False)
    theta = policy.theta_nominal
    ep = robot.task.run(robot.plant, lambda s: policy(s, theta))
    assert robot.run(theta, seed=1) == robot.run(theta, seed=2) == robot.task.outcome(ep)


def test_the_noise_is_what_the_system_declares(policy):
    cartpole = get_system("cartpole")
    noise = cartpole.episode_noise
    assert len(noise.initial_spread) == len(noise.measurement_std) == cartpole.nx and len(noise.input_std) == 1
    robot = SimulatedRobot(policy, instance_seed=None, duration_s=2.0)
    rng = np.random.default_rng(0)
    starts = [robot.task.run(robot.plant, lambda s: np.zeros(1), noise=noise, rng=rng).states[0] for _ in range(50)]
    offsets = np.abs(np.array(starts) - robot.task.initial_state())
    assert np.all(offsets <= np.array(noise.initial_spread)) and np.all(
        offsets.max(0) > 0.5 * np.array(noise.initial_spread)
    )
    # input noise on a saturated command stays within the actuator's bounds
    ep = robot.task.run(robot.plant, lambda s: np.array([8.9]), noise=noise, rng=rng)
    assert np.max(ep.inputs) == 9.0 and np.min(ep.inputs) < 8.9


def test_sizes_and_signs_are_checked():
    assert EpisodeNoise().check(4, 1) == []
    problems = EpisodeNoise(initial_spread=(0.1,), measurement_std=(0, 0, 0, -1), input_std=(0.1, 0.1)).check(4, 1)
    assert len(problems) == 3
