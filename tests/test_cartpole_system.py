"""The cartpole model: physics sanity, parameter data and the task reward."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from workers.episode import run_episode
from workers.errors import InvalidInputError, UnknownSystemError
from workers.plant import Plant
from workers.systems import get_system
from workers.systems.cartpole import L_ROD, M_ROD, G, episode_reward


def _f(system, x, u, theta):
    xs, us, ts = ca.SX.sym("x", 4), ca.SX.sym("u", 1), ca.SX.sym("t", 5)
    fun = ca.Function("f", [xs, us, ts], [system.dynamics(xs, us, ts)])
    return np.asarray(fun(x, u, theta)).ravel()


def _energy(theta, x):
    m_add, cart_m = theta[0], theta[1]
    m = m_add + M_ROD
    length = (L_ROD / 2 * M_ROD + L_ROD * m_add) / m
    inertia = M_ROD * L_ROD**2 / 12 + m_add * L_ROD**2
    _, ang, v, w = x
    kinetic = 0.5 * (cart_m + m) * v**2 + m * length * np.cos(ang) * v * w + 0.5 * (m * length**2 + inertia) * w**2
    return kinetic + m * G * length * np.cos(ang)


def test_parameters_in_paper_order(cartpole):
    assert cartpole.parameter_names == ("m_add", "M", "C1", "C2", "C3")
    np.testing.assert_allclose(cartpole.theta_bound, [0.016, 0.4, 2.0, 0.4, 0.008])
    assert cartpole.theta_nominal[1] == pytest.approx(0.7213426947227305)


@pytest.mark.parametrize("theta_eq", [0.0, np.pi])
def test_upright_and_hanging_are_equilibria(cartpole, theta_eq):
    np.testing.assert_allclose(_f(cartpole, [0.1, theta_eq, 0, 0], [0.0], cartpole.theta_nominal), 0, atol=1e-12)


def test_energy_is_conserved_without_friction_and_input(cartpole):
    theta = cartpole.theta_nominal.copy()
    theta[2] = 0.0  # C1: no velocity-dependent cart force
    theta[4] = 0.0  # C3: no joint friction
    theta[0] = 0.01
    plant = Plant(cartpole, theta, control_dt=0.01, sim_dt=0.0005)
    plant.theta = theta  # the physical clip keeps C1 ≤ 0, which 0 satisfies
    x0 = np.array([0.0, 2.0, 0.3, -1.0])
    ep = run_episode(plant, lambda x: np.zeros(1), x0, duration=3.0)
    energies = [_energy(theta, x) for x in ep.states]
    assert np.ptp(energies) < 1e-6 * max(1.0, abs(energies[0]))
    # with friction, energy must drop
    damped = run_episode(Plant(cartpole, cartpole.theta_nominal, 0.01), lambda x: np.zeros(1), x0, 3.0)
    assert _energy(cartpole.theta_nominal, damped.states[-1]) < _energy(cartpole.theta_nominal, x0) - 1e-3


def test_motor_pushes_cart_in_the_direction_of_the_voltage(cartpole):
    assert _f(cartpole, [0, np.pi, 0, 0], [9.0], cartpole.theta_nominal)[2] > 0


def test_random_instances_are_physical_and_within_bounds(cartpole):
    rng = np.random.default_rng(0)
    for _ in range(200):
        th = cartpole.random_instance(rng)
        assert th[4] >= 0 and th[1] > 0 and th[3] > 0
        assert np.all(np.abs(th - cartpole.theta_nominal) <= cartpole.theta_bound + 1e-12)


def test_unknown_system_and_bad_theta_are_rejected(cartpole):
    with pytest.raises(UnknownSystemError) as err:
        get_system("segway")
    assert err.value.field == "system" and "cartpole" in err.value.reason
    with pytest.raises(InvalidInputError) as err2:
        cartpole.theta_from_mapping({"Q": 1.0})
    assert err2.value.field == "theta.Q"
    with pytest.raises(InvalidInputError):
        cartpole.theta_from_mapping({"M": float("nan")})


def test_reward_of_hand_made_trajectories():
    k = 200
    upright_centre = np.zeros((k + 1, 4))
    assert episode_reward(upright_centre) == pytest.approx(1.0)
    hanging = np.zeros((k + 1, 4))
    hanging[:, 1] = np.pi
    assert episode_reward(hanging) == 0.0
    late = np.zeros((k + 1, 4))
    late[:50, 1] = np.pi  # upright from step 50 on: t_up = 150 steps
    late[50:, 0] = 0.1
    expected = 150 / 200 - 5 / 0.39 * 0.1**2
    assert episode_reward(late) == pytest.approx(expected)
    off_track = late.copy()
    off_track[10, 0] = 0.4
    assert episode_reward(off_track) == 0.0
    wrapped = np.zeros((k + 1, 4))
    wrapped[:, 1] = 2 * np.pi  # upright after a full turn counts as upright
    assert episode_reward(wrapped) == pytest.approx(1.0)
