"""The OCP in closed loop, and ∂u*/∂θ and ∂u*/∂x0 against finite differences of re-solves."""

from __future__ import annotations

import numpy as np
import pytest

from workers.episode import run_episode
from workers.mpc import MpcPolicy
from workers.plant import Plant
from workers.sample import FD_TOLERANCE, SampleStatus, solve_sample
from workers.sensitivity import compute_sensitivities, finite_difference_check, finite_difference_check_x0
from workers.solve import resolve_warm, solve_ocp
from workers.systems.cartpole import EPISODE_TRACK_LIMIT, UPRIGHT_BAND, episode_reward, wrap_angle


@pytest.mark.slow
def test_mpc_swings_up_from_hanging_and_holds_for_20_s(cartpole, cartpole_ocp):
    ep = run_episode(Plant(cartpole), MpcPolicy(cartpole_ocp), np.array([0.0, np.pi, 0.0, 0.0]), duration=20.0)
    assert not ep.diverged
    angle = np.abs(wrap_angle(ep.states[:, 1]))
    outside = np.nonzero(angle > UPRIGHT_BAND)[0]
    assert outside.size > 0 and outside[-1] * ep.dt < 6.0, "swung up within 6 s and stayed within ±15°"
    assert np.max(np.abs(ep.states[:, 0])) <= EPISODE_TRACK_LIMIT
    assert episode_reward(ep.states) > 0.6


def test_multistart_is_deterministic_and_keeps_lowest_cost(cartpole, cartpole_ocp):
    x0 = np.array([0.1, 2.5, 0.3, -4.0])
    a = solve_ocp(cartpole_ocp, x0, cartpole.theta_nominal, seed=3)
    b = solve_ocp(cartpole_ocp, x0, cartpole.theta_nominal, seed=3)
    assert a.converged and a.cost == b.cost and a.starts_used == b.starts_used
    converged = [r.cost for r in a.starts if r.return_status == "Solve_Succeeded"]
    assert a.cost == min(converged)
    assert 1 <= a.starts_used <= cartpole.ocp_settings.starts


def test_sensitivities_match_finite_differences_on_95_percent(cartpole, cartpole_ocp):
    rng = np.random.default_rng(2024)
    errors = []
    for i in range(20):
        res = solve_sample(cartpole_ocp, cartpole.default_region.sample(rng), seed=i, check_fd=True)
        assert res.status in (SampleStatus.OK, SampleStatus.DEGENERATE)
        if res.status is SampleStatus.OK:
            assert res.du_dtheta is not None and np.all(np.isfinite(res.du_dtheta))
            assert res.du_dtheta.shape == (cartpole.ocp_settings.horizon, 1, 5)
            assert res.du0_dx0.shape == (1, 4) and np.all(np.isfinite(res.du0_dx0))
            assert res.kkt_residual is not None and res.kkt_residual < 1e-4  # IPOPT's compl_inf_tol
            errors.append(max(res.fd_max_rel_error, res.fd_x0_max_rel_error))
        else:
            assert res.du_dtheta is None and res.du0_dx0 is None
    assert len(errors) >= 15
    assert np.mean(np.array(errors) <= FD_TOLERANCE) >= 0.95


def test_sensitivity_is_nonzero_off_the_bounds_and_checked(cartpole, cartpole_ocp):
    sol = solve_ocp(cartpole_ocp, np.array([-0.17, -0.35, 0.01, 1.07]), cartpole.theta_nominal)
    sens = compute_sensitivities(cartpole_ocp, sol)
    assert sens.regular
    u = cartpole_ocp.layout.split(sol.w)[1][:, 0]
    interior = np.abs(u) < 8.9
    assert interior.any()
    assert np.max(np.abs(sens.du_dtheta[interior, 0, 1])) > 0.1  # inputs off their bounds depend on M
    np.testing.assert_array_equal(sens.du_dtheta[~interior & (np.abs(u) > 9 - 1e-6), 0, :], 0.0)
    fd = finite_difference_check(cartpole_ocp, sol, sens.du_dtheta)
    assert fd.max_rel_error < FD_TOLERANCE
    # and a deliberately wrong gradient is caught by the check
    wrong = sens.du_dtheta.copy()
    k = int(np.argmax(np.where(interior, np.abs(sens.du_dtheta[:, 0, 1]), 0.0)))
    wrong[k, 0, 1] *= 1.5
    assert finite_difference_check(cartpole_ocp, sol, wrong).max_rel_error > 0.1
    # a check above refine_above is repeated at a tenth of the step: the FD's truncation error falls
    # as h², a wrong gradient's stays
    refined = finite_difference_check(cartpole_ocp, sol, sens.du_dtheta, refine_above=0.0)
    np.testing.assert_allclose(refined.steps, fd.steps / 10)
    assert refined.max_rel_error < FD_TOLERANCE
    assert finite_difference_check(cartpole_ocp, sol, wrong, refine_above=FD_TOLERANCE).max_rel_error > 0.1
    kept = finite_difference_check(cartpole_ocp, sol, sens.du_dtheta, refine_above=FD_TOLERANCE)
    np.testing.assert_array_equal(kept.steps, fd.steps)  # agreeing at the default step: not repeated


def test_initial_state_sensitivity_from_the_same_factorisation_matches_finite_differences(cartpole, cartpole_ocp):
    sol = solve_ocp(cartpole_ocp, np.array([-0.17, -0.35, 0.01, 1.07]), cartpole.theta_nominal)
    sens = compute_sensitivities(cartpole_ocp, sol)
    assert sens.regular and sens.du_dx0.shape == (cartpole.ocp_settings.horizon, 1, 4)
    u = cartpole_ocp.layout.split(sol.w)[1][:, 0]
    interior = np.abs(u) < 8.9
    assert np.max(np.abs(sens.du_dx0[interior, 0, :])) > 1.0  # the MPC's feedback: N per m, rad, m/s, rad/s
    np.testing.assert_array_equal(sens.du_dx0[~interior & (np.abs(u) > 9 - 1e-6), 0, :], 0.0)
    assert finite_difference_check_x0(cartpole_ocp, sol, sens.du_dx0).max_rel_error < FD_TOLERANCE
    wrong = sens.du_dx0.copy()
    k = int(np.argmax(np.where(interior, np.abs(sens.du_dx0[:, 0, 1]), 0.0)))
    wrong[k, 0, 1] *= 1.5  # ∂u_k/∂φ0 off by half
    assert finite_difference_check_x0(cartpole_ocp, sol, wrong).max_rel_error > 0.1


def test_bound_touching_the_unconstrained_optimum_is_flagged_degenerate(cartpole):
    """Put an input bound exactly at an interior optimum: the bound is active with a zero
    multiplier (strict complementarity fails), so the solution is not differentiable."""
    from workers.ocp import ParametricOcp

    ocp = ParametricOcp(cartpole)
    x0 = np.array([-0.17, -0.35, 0.01, 1.07])
    sol = solve_ocp(ocp, x0, cartpole.theta_nominal)
    u = ocp.layout.split(sol.w)[1][:, 0]
    k = int(np.argmax(np.abs(u) < 8.0))
    idx = ocp.layout.u_slice.start + k
    if u[k] >= 0:
        ocp.ubw[idx] = sol.w[idx]
    else:
        ocp.lbw[idx] = sol.w[idx]
    touched = resolve_warm(ocp, sol, cartpole.theta_nominal)
    assert touched.converged
    sens = compute_sensitivities(ocp, touched)
    assert not sens.strict_complementarity and sens.n_weakly_active >= 1
    assert not sens.regular  # with or without a (one-sided) ∂u*/∂θ, the sample counts as degenerate
