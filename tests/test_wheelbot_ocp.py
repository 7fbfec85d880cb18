"""The Mini Wheelbot's OCP: the stiff-safe discretisations and the receding-horizon MPC."""

from __future__ import annotations

import numpy as np
import pytest

from workers.episode import run_episode
from workers.mpc import MpcPolicy
from workers.ocp import ParametricOcp, radau_coefficients, rk4_step
from workers.plant import Plant
from workers.systems import get_system


@pytest.fixture(scope="module")
def wheelbot():
    return get_system("wheelbot")


def test_radau_coefficients_differentiate_polynomials_exactly():
    for degree in (1, 2, 3):
        tau, c = radau_coefficients(degree)
        assert tau[-1] == pytest.approx(1.0)
        nodes = np.concatenate([[0.0], tau])
        for power in range(degree + 1):  # the basis spans the polynomials of degree ≤ d
            np.testing.assert_allclose(nodes**power @ c, power * tau ** max(power - 1, 0), atol=1e-12)


def test_radau_step_is_stable_where_rk4_is_not_and_matches_cvodes(wheelbot):
    """From rest, the yaw rate relaxes with the friction pole (≈ −816 s⁻¹): RK4 at 20 ms
    amplifies that mode (|R(hλ)| ≈ 2000 at hλ ≈ −16) until the tanh saturates, Radau IIA
    damps it and stays on the CVODES solution of the plant."""
    x0 = np.array([0.0, 0.05, -0.04, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    u = np.array([0.02, -0.01])
    theta = wheelbot.theta_nominal
    rk4 = rk4_step(wheelbot, 0.02, 1)
    radau = ParametricOcp(wheelbot).step
    plant = Plant(wheelbot)
    x_rk = np.asarray(rk4(x0, u, theta)).ravel()
    x_ra = np.asarray(radau(x0, u, theta)).ravel()
    x_cv = plant.step(x0, u)
    # measured: ψ̇ after 20 ms is 8.07e-4 rad/s (CVODES), 8.35e-4 (Radau), 1.5e-2 (RK4)
    assert abs(x_ra[3] - x_cv[3]) < 1e-4 < 1e-2 < abs(x_rk[3] - x_cv[3])
    for _ in range(9):  # 0.2 s open loop on the unstable plant (measured: ≤ 4.0e-3 apart)
        x_ra = np.asarray(radau(x_ra, u, theta)).ravel()
        x_cv = plant.step(x_cv, u)
        assert np.max(np.abs(x_ra - x_cv)) < 1e-2


def test_collocation_layout_and_cartpole_default_is_rk4(wheelbot, cartpole_ocp):
    ocp = ParametricOcp(wheelbot)
    lay = ocp.layout
    n, d = wheelbot.ocp_settings.horizon, wheelbot.ocp_settings.collocation_degree
    assert lay.n_stages == d - 1 and lay.n_w == (n + 1) * 10 + n * 2 + n * 2 + n * (d - 1) * 10
    assert ocp.n_g == 10 + n * d * 10 + 2 * 2 * n
    assert cartpole_ocp.settings.integrator == "rk4" and cartpole_ocp.layout.n_stages == 0
    # terminal soft constraint: the last node of each tilt limit has the tighter bound
    tilt_rows = ocp.ubg[-4 * n :].reshape(4, n)
    np.testing.assert_array_equal(tilt_rows[:, -1], 0.1)
    np.testing.assert_array_equal(tilt_rows[:, :-1], 0.3)


@pytest.mark.slow
def test_mpc_balances_and_follows_a_90_degree_yaw_step(wheelbot):
    """Closed loop on the nominal plant (CVODES) from a 0.05 rad tilt in roll and pitch and a
    yaw error of −π/2: the turn is done and the robot upright after 1.2 s. The MPC solves to
    tol 1e-6 here: closed-loop control needs no sensitivities, and near rest, where yaw is
    only nonlinearly controllable, the 1e-10 of synthesis costs many iterations per step."""
    ocp = ParametricOcp(wheelbot, wheelbot.ocp_settings.model_copy(update={"ipopt_tol": 1e-6}))
    x0 = np.zeros(10)
    x0[:3] = (-np.pi / 2, 0.05, -0.05)
    ep = run_episode(Plant(wheelbot), MpcPolicy(ocp), x0, duration=1.2)
    assert not ep.diverged
    tilt = np.abs(ep.states[:, 1:3])
    assert np.max(tilt) < 0.31  # the soft limit 0.3 is active during the turn
    assert abs(ep.states[-1, 0]) < 0.05  # measured: 0.001 rad after 1.2 s
    assert np.max(tilt[-10:]) < 0.05  # upright again over the last 0.2 s
    assert np.max(np.abs(ep.inputs)) <= 0.35
