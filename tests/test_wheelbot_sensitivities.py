"""∂u*/∂θ (all 11 parameters) and ∂u*/∂x0 of the wheelbot's OCP against finite differences of re-solves."""

from __future__ import annotations

import numpy as np
import pytest

from workers.errors import InvalidInputError
from workers.ocp import ParametricOcp
from workers.sample import FD_TOLERANCE, SampleStatus, solve_sample
from workers.sensitivity import compute_sensitivities, finite_difference_check, finite_difference_check_x0
from workers.solve import resolve_warm, solve_ocp
from workers.systems import get_system

STATES = {
    # a yaw error with a small tilt: the turn is under way, inputs inside their limits
    "yaw_error": np.array([-0.5, 0.05, -0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
    # inside the default region, with roll, pitch and wheel rates and a spinning reaction wheel
    "region": np.array([0.23, -0.13, 0.02, -0.81, 0.43, 1.28, -1.03, -8.24, -6.05, 35.5]),
}


@pytest.fixture(scope="module")
def wheelbot():
    return get_system("wheelbot")


@pytest.fixture(scope="module")
def ocp(wheelbot):
    return ParametricOcp(wheelbot)


@pytest.mark.parametrize("name", sorted(STATES))
def test_sensitivities_of_all_parameters_match_finite_differences(wheelbot, ocp, name):
    res = solve_sample(ocp, STATES[name], seed=0, check_fd=True)
    assert res.status is SampleStatus.OK, res.ipopt_status
    assert res.du_dtheta.shape == (60, 2, 11) and np.all(np.isfinite(res.du_dtheta))
    assert res.kkt_residual < 1e-4
    assert res.fd_checked and res.fd_max_rel_error <= FD_TOLERANCE  # measured: 7e-5 and 3e-6
    assert res.du0_dx0.shape == (2, 10) and np.all(np.isfinite(res.du0_dx0))
    assert res.fd_x0_max_rel_error <= FD_TOLERANCE  # measured: 2e-6 and 9e-5
    # the first input feeds back on the tilt: N·m per rad (the Sobolev label is not trivial)
    assert np.max(np.abs(res.du0_dx0[:, 1:3])) > 0.1
    # the first input depends on the parameters (the sensitivity network has something to learn)
    assert np.max(np.abs(res.du_dtheta[0] * wheelbot.theta_bound)) > 1e-3  # N·m across a bound


def test_a_wrong_sensitivity_is_caught_and_a_touched_bound_is_degenerate(wheelbot):
    ocp = ParametricOcp(wheelbot)
    sol = solve_ocp(ocp, STATES["yaw_error"], wheelbot.theta_nominal)
    sens = compute_sensitivities(ocp, sol)
    assert sens.regular
    wrong = sens.du_dtheta.copy()
    wrong[0, 0, 1] *= 1.5  # ∂τ_W,0/∂m_B off by half
    assert finite_difference_check(ocp, sol, wrong).max_rel_error > 0.1
    wrong_x0 = sens.du_dx0.copy()
    wrong_x0[0, 1, 1] *= 1.5  # ∂τ_R,0/∂φ0 (roll) off by half
    assert finite_difference_check_x0(ocp, sol, wrong_x0).max_rel_error > 0.1
    # an input bound put exactly at an interior optimum: active with a zero multiplier
    u = ocp.layout.split(sol.w)[1]
    k = int(np.argmax(np.abs(u[:, 0]) < 0.3))
    idx = ocp.layout.u_slice.start + 2 * k
    if u[k, 0] >= 0:
        ocp.ubw[idx] = sol.w[idx]
    else:
        ocp.lbw[idx] = sol.w[idx]
    touched = resolve_warm(ocp, sol, wheelbot.theta_nominal)
    assert touched.converged
    flagged = compute_sensitivities(ocp, touched)
    assert not flagged.strict_complementarity and flagged.n_weakly_active >= 1 and not flagged.regular


def test_mirror_images_solve_to_mirrored_inputs_and_sensitivities(wheelbot, ocp):
    """The OCP is invariant under the declared symmetries: u*(S s) = S_u u*(s), and the same
    for ∂u*/∂θ, which is what training relies on when it adds mirror images. The free state
    q_R changes nothing."""
    x = STATES["region"]
    base = solve_sample(ocp, x, seed=0)
    sx, su = (np.asarray(v, dtype=float) for v in wheelbot.symmetries[1])
    image = solve_sample(ocp, sx * x, seed=0)
    assert base.status is SampleStatus.OK and image.status is SampleStatus.OK
    assert image.cost == pytest.approx(base.cost, rel=1e-9)
    np.testing.assert_allclose(image.u_opt[0], su * base.u_opt[0], atol=1e-7)
    scale = np.max(np.abs(base.du_dtheta[0]), axis=0)
    np.testing.assert_allclose(image.du_dtheta[0] / scale, su[:, None] * base.du_dtheta[0] / scale, atol=1e-6)
    moved = x.copy()
    moved[wheelbot.free_states[0]] += 2.0
    np.testing.assert_allclose(solve_sample(ocp, moved, seed=0).u_opt[0], base.u_opt[0], atol=1e-7)


def test_the_residual_band_ocp_plans_within_the_robots_clip_and_its_sensitivities_hold(wheelbot, ocp):
    """``bound_residual``: every predicted u_k lies within ±0.1 N·m of the deployed LQR's −K x_k,
    where the unbounded expert asks for more (the start of a turn), and ∂u*/∂θ, ∂u*/∂x0 of the
    banded optimum still match re-solves."""
    x = np.array([-1.2, 0.1, -0.08, 0.3, 0.2, -0.4, 0.5, 0.0, 3.0, -40.0])
    gain = wheelbot.policy_structure.gain_matrix(wheelbot.nx)
    free = solve_sample(ocp, x, seed=0)
    assert free.status is SampleStatus.OK
    assert np.max(np.abs(free.u_opt + free.x_opt[:-1] @ gain.T)) > 0.15  # measured: 0.17
    banded_ocp = ParametricOcp(wheelbot, wheelbot.ocp_settings.model_copy(update={"bound_residual": True}))
    banded = solve_sample(banded_ocp, x, seed=0, check_fd=True)
    assert banded.status is SampleStatus.OK, banded.ipopt_status
    residual = banded.u_opt + banded.x_opt[:-1] @ gain.T
    assert np.max(np.abs(residual)) <= 0.1 + 1e-6
    assert banded.cost > free.cost  # the band binds: a smaller feasible set
    assert banded.fd_checked and banded.fd_max_rel_error <= FD_TOLERANCE  # measured: 5e-5
    assert banded.fd_x0_max_rel_error <= FD_TOLERANCE  # measured: 2e-6


def test_the_residual_band_needs_an_lqr_residual_structure():
    cartpole = get_system("cartpole")
    with pytest.raises(InvalidInputError) as err:
        ParametricOcp(cartpole, cartpole.ocp_settings.model_copy(update={"bound_residual": True}))
    assert err.value.field == "options.bound_residual"
