"""LICQ and the second-order condition from sparse factorisations only, against the dense
reference (a pivoted QR null-space basis and the eigenvalues of the reduced Hessian)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

import workers.sensitivity as sens
from workers.sample import sample_rng
from workers.sensitivity import reduced_kkt_check
from workers.shard import cached_ocp
from workers.solve import solve_ocp


def dense_min_curvature(h: np.ndarray, j: np.ndarray) -> float:
    """λ_min(ZᵀHZ) with Z from the full QR of Jᵀ: the textbook computation."""
    q = sla.qr(j.T, mode="full")[0]
    z = q[:, j.shape[0] :]
    return float(np.linalg.eigvalsh(z.T @ h @ z)[0])


def _problem(n: int, m: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, n))
    return a @ a.T / n + 0.1 * np.eye(n), rng.standard_normal((m, n))


def test_positive_curvature_on_the_null_space_is_second_order():
    h, j = _problem(30, 12, 0)
    h = h - 0.5 * np.eye(30)  # indefinite in the full space: only its null-space part decides
    ref = dense_min_curvature(h, j)
    check = reduced_kkt_check(sp.csc_matrix(h), sp.csc_matrix(j))
    assert check.licq and check.factor is not None
    assert check.second_order == (ref > 0)
    assert check.min_curvature == pytest.approx(ref, rel=1e-8)


def test_negative_curvature_on_the_null_space_fails_second_order():
    h, j = _problem(30, 12, 1)
    q = sla.qr(j.T, mode="full")[0]
    z = q[:, 12:13]
    h_bad = h - 5.0 * (z @ z.T) * np.linalg.norm(h, 2)  # one direction of the null space curves down
    assert dense_min_curvature(h_bad, j) < 0
    check = reduced_kkt_check(sp.csc_matrix(h_bad), sp.csc_matrix(j))
    assert check.licq and not check.second_order and not check.regular


def test_dependent_constraints_fail_licq():
    h, j = _problem(20, 6, 2)
    j[5] = 2.0 * j[1] - j[3]
    check = reduced_kkt_check(sp.csc_matrix(h), sp.csc_matrix(j))
    assert not check.licq and not check.regular
    too_many = reduced_kkt_check(sp.csc_matrix(h[:4, :4]), sp.csc_matrix(j[:, :4]))
    assert not too_many.licq


def test_no_null_space_is_second_order_by_itself():
    h, j = _problem(8, 8, 3)
    check = reduced_kkt_check(sp.csc_matrix(h - 10 * np.eye(8)), sp.csc_matrix(j))
    assert check.regular and check.min_curvature is None


@pytest.mark.parametrize("system", ["cartpole", "wheelbot"])
def test_real_solutions_agree_with_the_dense_reference(system, monkeypatch):
    ocp = cached_ocp(system)
    seen = []

    def recording(h, j, seed=0):
        seen.append((h.toarray(), j.toarray()))
        return reduced_kkt_check(h, j, seed)

    monkeypatch.setattr(sens, "reduced_kkt_check", recording)
    region = ocp.system.default_region
    x0 = 0.3 * region.sample(sample_rng(1, 0)) if system == "wheelbot" else region.sample(sample_rng(1, 0))
    sol = solve_ocp(ocp, x0, ocp.system.theta_nominal)
    assert sol.converged
    result = sens.compute_sensitivities(ocp, sol)
    ((h, j),) = seen
    ref = dense_min_curvature(h, j)
    check = reduced_kkt_check(sp.csc_matrix(h), sp.csc_matrix(j))
    assert result.second_order == (ref > 0) == check.second_order
    assert check.min_curvature == pytest.approx(ref, rel=1e-6)
    # LICQ as a rank-revealing pivoted QR of J_Aᵀ sees it: R's diagonal far from zero
    diag = np.abs(np.diag(sla.qr(j.T, mode="r", pivoting=True)[0]))
    assert result.licq == check.licq == bool(diag[-1] > 1e-9 * diag[0])
