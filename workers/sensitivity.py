"""Parametric sensitivities ∂u*/∂θ and ∂u*/∂x0 of an OCP solution from its KKT system, their
degeneracy checks, and an independent check against finite differences of warm-started re-solves.

At a strict local minimum that satisfies LICQ, strict complementarity and the second-order
sufficient condition, the solution w*(θ) is differentiable (implicit function theorem on the
KKT conditions restricted to the active set A):

    [ ∇²_ww L   J_Aᵀ ] [ dw/dp ]     [ ∇²_wp L ]
    [ J_A        0   ] [ dλ/dp ] = − [ ∂g_A/∂p ]

with the variables on active bounds held fixed, for every entry of the OCP's parameter vector
p = [x0 | θ] at once: x0 enters only the initial-state constraint X_0 − x0 = 0, so its columns
of the right-hand side are those of −I there, and ∂u*/∂x0 costs one more set of right-hand
sides of the same factorisation, no re-solve. The active set is read from the constraint
residuals and the multipliers together; a constraint whose residual and multiplier are both
near zero, so that neither clearly dominates the other, breaks strict complementarity and the
sample is ``degenerate``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from workers.ocp import ParametricOcp
from workers.solve import OcpSolution, resolve_warm

AMBIGUITY = 1e-3
"""A bound with residual r ≥ 0 and multiplier |λ| is active when λ/(λ+r) > 1 − AMBIGUITY,
inactive when it is < AMBIGUITY, and ambiguous in between. At an interior-point solution an
active constraint has r ≈ μ/λ ≪ λ and an inactive one λ ≈ μ/r ≪ r; a constraint that is
active with a zero multiplier (strict complementarity fails) ends with r ≈ λ ≈ √μ."""


@dataclass
class SensitivityResult:
    """∂u*/∂θ and ∂u*/∂x0 of one solution and how trustworthy they are.

    du_dtheta: (N, nu, n_theta) array, input units per unit of θ_j (V per kg, …), or None
    when the solution is degenerate or the KKT system could not be solved.
    """

    du_dtheta: np.ndarray | None
    dx_dtheta: np.ndarray | None
    """(N+1, nx, n_theta) sensitivities of the optimal state trajectory, or None."""
    du_dx0: np.ndarray | None
    """(N, nu, nx) sensitivities of the optimal inputs to the initial state, input units per unit
    of state x0_i (the feedback gain of the MPC linearised at x0 is −du_dx0[0]), or None."""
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


@dataclass
class ReducedKktCheck:
    """LICQ and the second-order condition of a reduced KKT system, and its factorisation."""

    licq: bool
    second_order: bool
    min_curvature: float | None
    """Smallest eigenvalue of the reduced Hessian ZᵀHZ (Z: an orthonormal null-space basis of
    J_A); None where LICQ fails or the null space is empty."""
    factor: spla.SuperLU | None
    """Sparse LU of K = [[H, J_Aᵀ], [J_A, 0]], or None where K is singular."""

    @property
    def regular(self) -> bool:
        return self.licq and self.second_order and self.factor is not None


GRAM_TOL = 1e-13
"""LICQ holds when the smallest pivot of the row-normalised Gram matrix J_A J_Aᵀ exceeds this
(σ_min of the row-normalised J_A above ~3e-7; rounding leaves ~1e-16 for dependent rows)."""
CURVATURE_TOL = 1e-10
"""The second-order condition holds when λ_min(ZᵀHZ) > this × max(1, λ_max(ZᵀHZ))."""


def reduced_kkt_check(h: sp.csc_matrix, j_a: sp.csc_matrix, seed: int = 0) -> ReducedKktCheck:
    """LICQ and second-order sufficiency of the KKT matrix K = [[H, J_Aᵀ], [J_A, 0]] (H: (n, n),
    J_A: (m, n)) by sparse factorisations only.

    LICQ: the sparse LU of the Gram matrix of J_A's rows scaled to unit norm (SPD exactly when J_A
    has full row rank) has no pivot below GRAM_TOL. Second order: with K nonsingular, the (1,1) block of
    K⁻¹ is Z (ZᵀHZ)⁻¹ Zᵀ; its range is found from k > n − m random right-hand sides of one sparse
    LU of K, and the eigenvalues of its projection onto that range are those of (ZᵀHZ)⁻¹. A dense
    pivoted QR of J_Aᵀ gave the same figures at 20× the cost (0.35 s of the wheelbot's 0.4 s)."""
    n, m = h.shape[0], j_a.shape[0]
    if m > n:
        return ReducedKktCheck(False, False, None, None)
    if m:
        # rows scaled to unit norm: the Gram matrix has a unit diagonal, and its smallest pivot
        # bounds its smallest eigenvalue, σ_min² of the scaled J_A
        norms = np.sqrt(np.asarray(j_a.multiply(j_a).sum(axis=1)).ravel())
        if np.any(norms == 0.0):
            return ReducedKktCheck(False, False, None, None)
        scaled = sp.diags(1.0 / norms) @ j_a
        try:
            pivots = np.abs(spla.splu(sp.csc_matrix(scaled @ scaled.T)).U.diagonal())
            licq = bool(pivots.min() > GRAM_TOL)
        except RuntimeError:  # SuperLU: "Factor is exactly singular"
            licq = False
        if not licq:
            return ReducedKktCheck(False, False, None, None)
    try:
        factor = spla.splu(sp.bmat([[h, j_a.T], [j_a, None]], format="csc"))
    except RuntimeError:  # singular with LICQ holding: ZᵀHZ is singular
        return ReducedKktCheck(True, False, None, None)
    null_dim = n - m
    if null_dim == 0:
        return ReducedKktCheck(True, True, None, factor)
    rng = np.random.default_rng(seed)
    probe = np.vstack([rng.standard_normal((n, null_dim + 8)), np.zeros((m, null_dim + 8))])
    block = factor.solve(probe)[:n]  # = Z (ZᵀHZ)⁻¹ Zᵀ R
    basis = np.linalg.svd(block, full_matrices=False)[0][:, :null_dim]
    inverse = basis.T @ factor.solve(np.vstack([basis, np.zeros((m, null_dim))]))[:n]
    mu = np.linalg.eigvalsh(0.5 * (inverse + inverse.T))  # eigenvalues of (ZᵀHZ)⁻¹
    if not np.all(np.isfinite(mu)) or np.any(mu == 0.0):
        return ReducedKktCheck(True, False, None, factor)
    curvature = np.sort(1.0 / mu)  # the eigenvalues of ZᵀHZ
    second_order = bool(curvature[0] > CURVATURE_TOL * max(1.0, abs(curvature[-1])))
    return ReducedKktCheck(True, second_order, float(curvature[0]), factor)


def compute_sensitivities(ocp: ParametricOcp, sol: OcpSolution) -> SensitivityResult:
    """∂u*/∂θ, ∂x*/∂θ and ∂u*/∂x0 at a converged solution, by one factorisation of the reduced
    KKT system; no re-solve."""
    lay = ocp.layout
    p = ocp.parameter_vector(sol.x0, sol.theta)
    # CasADi's sparse matrices straight to scipy's: a dense copy of them (np.asarray) cost 0.3 s
    # of the wheelbot's 0.8 s per sample
    grad_f, jac_g, hess, d2_wp, dg_dp, g = (sp.csr_matrix(a.sparse()) for a in ocp.derivatives(sol.w, p, sol.lam_g))
    grad_f, g = grad_f.toarray().ravel(), g.toarray().ravel()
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
    j_sp = sp.csc_matrix(jac_g[rows][:, free])
    h_ff = sp.csc_matrix(hess[free][:, free])
    n_f = int(free.sum())
    check = reduced_kkt_check(h_ff, j_sp)
    du = dx = du_dx0 = None
    if check.regular:
        rhs = -np.vstack([d2_wp[free].toarray(), dg_dp[rows].toarray()])  # columns: x0 (nx) | θ (n_theta)
        sol_dw = check.factor.solve(rhs)  # type: ignore[union-attr]
        if np.all(np.isfinite(sol_dw)):
            dw = np.zeros((lay.n_w, p.size))
            dw[free] = sol_dw[:n_f]
            n, th = lay.horizon, lay.theta_slice
            du_all = dw[lay.u_slice].reshape(n, lay.nu, -1)
            du, du_dx0 = du_all[:, :, th], du_all[:, :, : th.start]
            dx = dw[lay.x_slice].reshape(n + 1, lay.nx, -1)[:, :, th]
    licq, second_order = check.licq, check.second_order
    return SensitivityResult(du, dx, du_dx0, kkt_residual, licq, strict, second_order, n_active, n_weak)


@dataclass
class FiniteDifferenceCheck:
    """Agreement of an analytic sensitivity of u* with central differences of warm-started
    re-solves at p ± h_j e_j, for one block of the parameter vector (θ or x0)."""

    fd: np.ndarray | None
    """(N, nu, n) central-difference sensitivities (n = n_theta or nx), or None if a re-solve failed."""
    max_rel_error: float
    """max over entries of |S − FD| / max(|FD|, scale_j); inf if a re-solve failed."""
    steps: np.ndarray
    """h_j per perturbed entry, in its unit."""


def sensitivity_scale(ocp: ParametricOcp, half_range: np.ndarray | None = None) -> np.ndarray:
    """scale_j: the sensitivity that moves an input by 1% of its range across p_j's range,
    0.01 · (u_max − u_min) / (2 · half_range_j), per entry: (n,) array. ``half_range``: θ's
    bounds (the default) or the state half-widths of :func:`state_half_range`.

    It is the floor of the denominator of the relative error, so entries that are zero in
    truth (inputs on their bounds, parameters or states that do not matter at a state) are
    judged against a physically meaningful size instead of against zero.
    """
    sys = ocp.system
    half_range = sys.theta_bound if half_range is None else np.asarray(half_range, dtype=float)
    u_range = float(np.max(np.asarray(sys.u_max) - np.asarray(sys.u_min)))
    return 0.01 * u_range / (2 * half_range)


def state_half_range(ocp: ParametricOcp) -> np.ndarray:
    """(nx,) half-widths of the system's default sampling region, in state units: the size of an
    initial-state perturbation that the finite-difference steps and scales of x0 refer to."""
    region = ocp.system.default_region
    return 0.5 * (np.asarray(region.upper, dtype=float) - np.asarray(region.lower, dtype=float))


def _check(
    ocp: ParametricOcp,
    sol: OcpSolution,
    analytic: np.ndarray,
    half_range: np.ndarray,
    rel_step: float,
    perturb: Callable[[int, float], tuple[np.ndarray, np.ndarray]],
    refine_above: float | None = None,
) -> FiniteDifferenceCheck:
    """Central differences of u* under ``perturb(j, h) → (x0, θ)`` against ``analytic`` (N, nu, n),
    with steps h_j = rel_step · half_range_j. ``refine_above``: where the error exceeds it, the
    check is repeated at a tenth of the step, and that check is the result: a central difference's
    truncation error falls as h², and where u* curves strongly it alone exceeds the tolerance at
    the default step (on wheelbot task states, the failing checks' errors fell a hundredfold per
    tenfold smaller step), while the re-solves' tolerance keeps the rounding error far below it."""
    steps = rel_step * half_range
    result = _central_differences(ocp, sol, analytic, half_range, steps, perturb)
    if refine_above is not None and result.max_rel_error > refine_above:
        return _check(ocp, sol, analytic, half_range, rel_step / 10, perturb)
    return result


def _central_differences(
    ocp: ParametricOcp,
    sol: OcpSolution,
    analytic: np.ndarray,
    half_range: np.ndarray,
    steps: np.ndarray,
    perturb: Callable[[int, float], tuple[np.ndarray, np.ndarray]],
) -> FiniteDifferenceCheck:
    lay = ocp.layout
    fd = np.zeros_like(analytic)
    for j in range(steps.size):
        us = []
        for sign in (1.0, -1.0):
            x0, theta = perturb(j, sign * steps[j])
            re = resolve_warm(ocp, sol, theta, x0)
            if not re.converged:
                return FiniteDifferenceCheck(None, float("inf"), steps)
            us.append(lay.split(re.w)[1])
        fd[:, :, j] = (us[0] - us[1]) / (2 * steps[j])
    denom = np.maximum(np.abs(fd), sensitivity_scale(ocp, half_range)[None, None, :])
    return FiniteDifferenceCheck(fd, float(np.max(np.abs(analytic - fd) / denom)), steps)


def finite_difference_check(
    ocp: ParametricOcp,
    sol: OcpSolution,
    du_dtheta: np.ndarray,
    rel_step: float = 1e-4,
    refine_above: float | None = None,
) -> FiniteDifferenceCheck:
    """Compare ``du_dtheta`` (N, nu, n_theta) with central differences in θ: h_j = rel_step · bound_j
    (``refine_above``: see :func:`_check`)."""

    def perturb(j: int, h: float) -> tuple[np.ndarray, np.ndarray]:
        theta = sol.theta.copy()
        theta[j] += h
        return sol.x0, theta

    return _check(ocp, sol, du_dtheta, ocp.system.theta_bound, rel_step, perturb, refine_above)


def finite_difference_check_x0(
    ocp: ParametricOcp,
    sol: OcpSolution,
    du_dx0: np.ndarray,
    rel_step: float = 1e-5,
    refine_above: float | None = None,
) -> FiniteDifferenceCheck:
    """Compare ``du_dx0`` (N, nu, nx) with central differences in the initial state:
    h_i = rel_step · (half-width of the default region in state i).

    The default step is a tenth of θ's: u* curves more across its region in x0 than across θ's
    bounds (on the wheelbot a yaw step of 2e-4 rad left a truncation error of 9e-3 in ∂u*_5/∂ψ,
    2e-5 rad left 9e-5, the h² of a central difference), and the re-solves' tolerance keeps the
    rounding error of the smaller step far below FD_TOLERANCE."""

    def perturb(i: int, h: float) -> tuple[np.ndarray, np.ndarray]:
        x0 = sol.x0.copy()
        x0[i] += h
        return x0, sol.theta

    return _check(ocp, sol, du_dx0, state_half_range(ocp), rel_step, perturb, refine_above)
