"""FATROP on the stage-order NLP: the same NLP, solutions mapped back to the OCP's layout, their
sensitivities against finite differences of re-solves, and IPOPT's fallback recorded."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest

from workers.job import JobSpec
from workers.ocp import ParametricOcp
from workers.sample import FD_TOLERANCE, SampleStatus, solve_sample
from workers.sensitivity import compute_sensitivities, finite_difference_check
from workers.shard import arrow_schema, rows_to_table
from workers.solve import call_nlp, resolve_warm, shifted_start, solve_continued, solve_ocp
from workers.systems import get_system

X0 = np.array([-0.17, -0.35, 0.01, 1.07])
"""A cartpole state whose optimum has inputs on and off their bounds (test_ocp_and_sensitivities)."""


def fatrop_ocp(system, **update) -> ParametricOcp:
    return ParametricOcp(system, system.ocp_settings.model_copy(update={"solver": "fatrop", **update}))


def evaluate(nlp_w, nlp_p, f, g, w, p):
    out = ca.Function("nlp", [nlp_w, nlp_p], [f, g])(w, p)
    return float(out[0]), np.asarray(out[1]).ravel()


@pytest.mark.parametrize("name", ["cartpole", "wheelbot"])
def test_the_stage_order_nlp_is_the_same_nlp(name):
    """At any point the stage-order NLP (lifted with collocation) has the original's cost and
    constraints, row for row, and its extra rows (x_{k+1} − e_k) vanish where e_k = x_{k+1}."""
    system = get_system(name)
    ocp = fatrop_ocp(system, bound_residual=name == "wheelbot")
    nlp = ocp.stagewise
    rng = np.random.default_rng(0)
    w = 0.3 * rng.standard_normal(ocp.layout.n_w)
    p = np.concatenate([0.1 * rng.standard_normal(system.nx), system.theta_nominal])
    f, g = evaluate(ocp.w_sym, ocp.p_sym, ocp.f_expr, ocp.g_expr, w, p)
    fs, gs = evaluate(nlp.w_sym, ocp.p_sym, nlp.f_expr, nlp.g_expr, nlp.to_stage(w), p)
    assert fs == pytest.approx(f, rel=1e-12)
    np.testing.assert_allclose(gs[nlp.g_pos], g, rtol=1e-12, atol=1e-12)
    extra = np.setdiff1d(np.arange(nlp.n_g), nlp.g_pos)
    lifted = (ocp.settings.horizon * system.nx) if ocp.settings.integrator == "collocation" else 0
    assert nlp.n_w == ocp.layout.n_w + lifted and extra.size == lifted
    np.testing.assert_array_equal(gs[extra], 0.0)
    bounds = nlp.bounds()
    np.testing.assert_array_equal(bounds["lbx"][nlp.w_pos], ocp.lbw)
    np.testing.assert_array_equal(bounds["ubg"][nlp.g_pos], ocp.ubg)


def test_fatrop_solution_maps_back_to_ipopts_and_its_sensitivities_match_finite_differences(cartpole):
    ocp = fatrop_ocp(cartpole)
    sol = solve_ocp(ocp, X0, cartpole.theta_nominal)
    assert sol.converged and sol.solver == "fatrop" and sol.fallbacks == 0
    # IPOPT from FATROP's primal-dual point stays there: the same optimum, the same multipliers
    ipopt = ParametricOcp(cartpole)
    again = resolve_warm(ipopt, sol, cartpole.theta_nominal)
    assert again.converged and again.solver == "ipopt"
    np.testing.assert_allclose(again.w, sol.w, atol=1e-6)
    np.testing.assert_allclose(again.lam_g, sol.lam_g, atol=1e-5 * max(1.0, np.max(np.abs(sol.lam_g))))
    sens = compute_sensitivities(ocp, sol)
    assert sens.regular and sens.kkt_residual < 1e-4
    # re-solves by FATROP itself (warm, primal only) and by IPOPT agree with the KKT sensitivities
    assert finite_difference_check(ocp, sol, sens.du_dtheta).max_rel_error < FD_TOLERANCE
    assert finite_difference_check(ipopt, sol, sens.du_dtheta).max_rel_error < FD_TOLERANCE
    np.testing.assert_allclose(compute_sensitivities(ipopt, again).du_dtheta, sens.du_dtheta, atol=1e-4)


def test_a_fatrop_sample_of_the_lifted_wheelbot_ocp_is_checked_against_finite_differences():
    wheelbot = get_system("wheelbot")
    ocp = fatrop_ocp(wheelbot)
    x0 = np.array([-0.5, 0.05, -0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    res = solve_sample(ocp, x0, seed=0, check_fd=True)
    assert res.status is SampleStatus.OK and res.solver == "fatrop", res.ipopt_status
    assert res.fd_checked and res.fd_max_rel_error <= FD_TOLERANCE
    assert res.fd_x0_max_rel_error <= FD_TOLERANCE


def test_where_fatrop_fails_ipopt_solves_and_the_row_and_the_dataset_say_so(cartpole):
    ocp = fatrop_ocp(cartpole)
    # a FATROP that can only fail: one iteration
    options = ocp._fatrop_options(warm=False)
    options["fatrop"] = {**options["fatrop"], "max_iter": 1}
    ocp.__dict__["fatrop_solver"] = ca.nlpsol("one", "fatrop", ocp.stagewise.nlp(), options)
    res = solve_sample(ocp, X0, seed=0)
    assert res.status is SampleStatus.OK and res.solver == "ipopt"
    sol = solve_ocp(ocp, X0, cartpole.theta_nominal)
    assert sol.solver == "ipopt" and sol.fallbacks >= 1
    reference = solve_ocp(ParametricOcp(cartpole), X0, cartpole.theta_nominal)
    assert sol.cost == pytest.approx(reference.cost, rel=1e-8)  # IPOPT from the same starts
    spec = JobSpec("cartpole", 1).shard("job", 0)
    table = rows_to_table(arrow_schema(ocp, spec), spec, [res])
    assert table.column("solver").to_pylist() == ["ipopt"]
    meta = json.loads(table.schema.metadata[b"paampc"])
    assert meta["solver"] == "fatrop" and meta["solver_options"]["solver"] == "fatrop"


def test_a_capped_warm_start_goes_on_to_the_next_attempt_and_the_solve_still_converges(cartpole):
    ocp = ParametricOcp(cartpole)
    theta = cartpole.theta_nominal
    previous = solve_ocp(ocp, X0, theta)
    x1 = ocp.layout.split(previous.w)[0][1] + 0.05  # one interval on, off the prediction
    free = solve_continued(ocp, x1, theta, previous)
    assert free.converged and free.iterations > 1 and ocp.continued_solver is ocp.warm_solver
    capped_ocp = ParametricOcp(cartpole, cartpole.ocp_settings.model_copy(update={"continued_max_iter": 1}))
    capped = solve_continued(capped_ocp, x1, theta, previous)
    # the warm attempt stops after its one iteration; the cold primal start from the same point
    # (the cartpole has no homotopy) then converges, and the sample counts both
    cold = call_nlp(ocp, ocp.parameter_vector(x1, theta), shifted_start(ocp, previous, x1))
    assert capped.converged and capped.iterations == 1 + cold.iterations
    assert capped.cost == pytest.approx(cold.cost, rel=1e-9)
