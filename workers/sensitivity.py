"""Parametric sensitivities ∂u*/∂θ of an OCP solution from its KKT system, their degeneracy
checks, and an independent check against finite differences of warm-started re-solves.

At a strict local minimum that satisfies LICQ, strict complementarity and the second-order
sufficient condition, the solution w*(θ) is differentiable (implicit function theorem on the
KKT conditions restricted to the active set A):

    [ ∇²_ww L   J_Aᵀ ] [ dw/dθ ]     [ ∇²_wθ L ]
    [ J_A        0   ] [ dλ/dθ ] = − [ ∂g_A/∂θ ]

with the variables on active bounds held fixed. The active set is read from the constraint
residuals and the multipliers together; a constraint whose residual and multiplier are both
near zero, so that neither clearly dominates the other, breaks strict complementarity and the
sample is ``degenerate``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from workers.ocp import ParametricOcp
from workers.solve import OcpSolution, resolve_warm

AMBIGUITY = 1e-3
"""A bound with residual r ≥ 0 and multiplier |λ| is active when λ/(λ+r) > 1 − AMBIGUITY,
inactive when it is < AMBIGUITY, and ambiguous in between. At an interior-point solution an
active constraint has r ≈ μ/λ ≪ λ and an inactive one λ ≈ μ/r ≪ r; a constraint that is
active with a zero multiplier (strict complementarity fails) ends with r ≈ λ ≈ √μ."""
LICQ_TOL = 1e-9
"""LICQ holds when the smallest diagonal entry of R in the column-pivoted QR of J_Aᵀ exceeds
this times the largest (a rank-revealing estimate of σ_min/σ_max)."""


@dataclass
class SensitivityResult:
    """∂u*/∂θ of one solution and how trustworthy it is.

    du_dtheta: (N, nu, n_theta) array, input units per unit of θ_j (V per kg, …), or None
    when the solution is degenerate or the KKT system could not be solved.
    """

    du_dtheta: np.ndarray | None
    dx_dtheta: np.ndarray | None
    """(N+1, nx, n_theta) sensitivities of the optimal state trajectory, or None."""
    kkt_residual: float
    """Max-norm of the KKT conditions at the solution: stationarity, primal feasibility and
    complementarity."""
    licq: bool
    """The gradients of the equality and active constraints are linearly independent."""
    strict_complementarity: bool
    """Every constraint on its boundary has a clearly non-zero multiplier."""
    second_order: bool
    """The Hessian of the Lagrangian is positive definite on the null space of J_A."""
    n_active: int
    """Number of active inequalities and bounds."""
    n_weakly_active: int
    """Constraints on their boundary with a near-zero multiplier (strict complementarity fails)."""

    @property
    def regular(self) -> bool:
        return self.licq and self.strict_complementarity and self.second_order and self.du_dtheta is not None


def _classify(residual: np.ndarray, multiplier: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(active, ambiguous) masks from a bound's residual r ≥ 0 and its |multiplier|."""
    residual = np.maximum(residual, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(np.isfinite(residual), multiplier / (multiplier + residual), 0.0)
    share = np.nan_to_num(share, nan=0.0)
    active = share > 1.0 - AMBIGUITY
    ambiguous = (share >= AMBIGUITY) & ~active
    return active, ambiguous


def compute_sensitivities(ocp: ParametricOcp, sol: OcpSolution) -> SensitivityResult:
    """∂u*/∂θ (and ∂x*/∂θ) at a converged solution, by one linear solve of the reduced KKT
    system; no re-solve."""
    lay = ocp.layout
    p = ocp.parameter_vector(sol.x0, sol.theta)
    grad_f, jac_g, hess, d2_wt, dg_dt, g = (np.asarray(a) for a in ocp.derivatives(sol.w, p, sol.lam_g))
    grad_f, g = grad_f.ravel(), g.ravel()
    lam_g, lam_x, w = sol.lam_g, sol.lam_x, sol.w

    stationarity = grad_f + jac_g.T @ lam_g + lam_x
    infeas = np.maximum(np.maximum(ocp.lbg - g, g - ocp.ubg), 0.0)
    infeas_w = np.maximum(np.maximum(ocp.lbw - w, w - ocp.ubw), 0.0)

    is_eq = ocp.lbg == ocp.ubg
    # inequality rows: only one finite side in this OCP family; use the side the multiplier points to
    res_up = np.where(np.isfinite(ocp.ubg), ocp.ubg - g, np.inf)
    res_lo = np.where(np.isfinite(ocp.lbg), g - ocp.lbg, np.inf)
    res_g = np.where(lam_g >= 0, res_up, res_lo)
    res_g = np.minimum(res_g, np.minimum(res_up, res_lo))
    act_g, weak_g = _classify(np.where(is_eq, 0.0, res_g), np.abs(lam_g))
    act_g = act_g & ~is_eq
    weak_g = weak_g & ~is_eq

    res_wu = np.where(np.isfinite(ocp.ubw), ocp.ubw - w, np.inf)
    res_wl = np.where(np.isfinite(ocp.lbw), w - ocp.lbw, np.inf)
    res_w = np.minimum(res_wu, res_wl)
    act_w, weak_w = _classify(res_w, np.abs(lam_x))

    comp_g = np.abs(lam_g[~is_eq]) * np.minimum(np.abs(res_g[~is_eq]), 1e6)
    comp_w = np.abs(lam_x) * np.minimum(np.abs(res_w), 1e6)
    kkt_residual = float(
        max(
            np.max(np.abs(stationarity)),
            np.max(infeas, initial=0.0),
            np.max(infeas_w, initial=0.0),
            np.max(comp_g, initial=0.0),
            np.max(comp_w, initial=0.0),
        )
    )
    n_weak = int(weak_g.sum() + weak_w.sum())
    n_active = int(act_g.sum() + act_w.sum())
    strict = n_weak == 0

    free = ~act_w
    rows = is_eq | act_g
    j_a = jac_g[np.ix_(rows, free)]
    h_ff = hess[np.ix_(free, free)]
    n_f, m = int(free.sum()), int(rows.sum())

    licq = m <= n_f
    second_order = False
    null_dim = n_f - m
    if licq:
        # one pivoted QR of J_Aᵀ gives LICQ and a null-space basis for the second-order check;
        # it costs a tenth of an SVD at n_f ≈ 1300 (0.15 s against 1.3 s)
        q, r, _ = sla.qr(j_a.T, mode="full", pivoting=True)
        diag = np.abs(np.diag(r))
        licq = bool(diag.size == 0 or diag[-1] > LICQ_TOL * diag[0])
        if licq:
            z = q[:, m:]
            if null_dim == 0:
                second_order = True
            else:
                rh = z.T @ h_ff @ z
                eig = np.linalg.eigvalsh(0.5 * (rh + rh.T))
                second_order = bool(eig[0] > 1e-10 * max(1.0, abs(eig[-1])))

    du = dx = None
    if licq and second_order:
        # the KKT matrix of an OCP is sparse (banded by node): a sparse LU is ~10× faster than
        # a dense solve at n_f + m ≈ 2500
        j_sp = sp.csc_matrix(j_a)
        kkt = sp.bmat([[sp.csc_matrix(h_ff), j_sp.T], [j_sp, None]], format="csc")
        rhs = -np.vstack([d2_wt[free], dg_dt[rows]])
        try:
            sol_dw = spla.splu(kkt).solve(rhs)
        except (RuntimeError, ValueError):  # SuperLU: "Factor is exactly singular"
            sol_dw = None
        if sol_dw is not None and np.all(np.isfinite(sol_dw)):
            dw = np.zeros((lay.n_w, sol.theta.size))
            dw[free] = sol_dw[:n_f]
            n = lay.horizon
            du = dw[lay.u_slice].reshape(n, lay.nu, -1)
            dx = dw[lay.x_slice].reshape(n + 1, lay.nx, -1)
    return SensitivityResult(du, dx, kkt_residual, licq, strict, second_order, n_active, n_weak)


@dataclass
class FiniteDifferenceCheck:
    """Agreement of ∂u*/∂θ with central differences of warm-started re-solves at θ ± h_j e_j."""

    fd_du_dtheta: np.ndarray | None
    """(N, nu, n_theta) central-difference sensitivities, or None if a re-solve failed."""
    max_rel_error: float
    """max over entries of |S − FD| / max(|FD|, scale_j); inf if a re-solve failed."""
    steps: np.ndarray
    """h_j per parameter."""


def sensitivity_scale(ocp: ParametricOcp) -> np.ndarray:
    """scale_j: the sensitivity that moves an input by 1% of its range across θ_j's bound,
    0.01 · (u_max − u_min) / (2 · bound_j), per parameter: (n_theta,) array.

    It is the floor of the denominator of the relative error, so entries that are zero in
    truth (inputs on their bounds, parameters that do not matter at a state) are judged
    against a physically meaningful size instead of against zero.
    """
    sys = ocp.system
    u_range = float(np.max(np.asarray(sys.u_max) - np.asarray(sys.u_min)))
    return 0.01 * u_range / (2 * sys.theta_bound)


def finite_difference_check(
    ocp: ParametricOcp, sol: OcpSolution, du_dtheta: np.ndarray, rel_step: float = 1e-4
) -> FiniteDifferenceCheck:
    """Compare ``du_dtheta`` with central differences: h_j = rel_step · bound_j."""
    sys = ocp.system
    steps = rel_step * sys.theta_bound
    lay = ocp.layout
    fd = np.zeros_like(du_dtheta)
    for j in range(sys.n_theta):
        us = []
        for sign in (1.0, -1.0):
            theta = sol.theta.copy()
            theta[j] += sign * steps[j]
            re = resolve_warm(ocp, sol, theta)
            if not re.converged:
                return FiniteDifferenceCheck(None, float("inf"), steps)
            us.append(lay.split(re.w)[1])
        fd[:, :, j] = (us[0] - us[1]) / (2 * steps[j])
    scale = sensitivity_scale(ocp)
    denom = np.maximum(np.abs(fd), scale[None, None, :])
    return FiniteDifferenceCheck(fd, float(np.max(np.abs(du_dtheta - fd) / denom)), steps)
