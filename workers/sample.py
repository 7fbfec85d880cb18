"""One sample of the synthesis: solve the OCP from a state, compute and grade ∂u*/∂θ and ∂u*_0/∂x0."""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from workers.ocp import ParametricOcp
from workers.sensitivity import compute_sensitivities, finite_difference_check, finite_difference_check_x0
from workers.solve import OcpSolution, solve_continued, solve_ocp

FD_TOLERANCE = 1e-3
"""A checked sample agrees with finite differences when its max relative errors (in θ and in x0)
are at most this."""


class SampleStatus(StrEnum):
    """Numerical status of one sample, stored in every row."""

    OK = "ok"
    """Converged, regular (LICQ, strict complementarity, second order): sensitivities valid."""
    INFEASIBLE = "infeasible"
    """IPOPT reported local infeasibility from every start."""
    DEGENERATE = "degenerate"
    """Converged, but the solution is not differentiable (or its KKT system is singular):
    the inputs are stored, the sensitivities are not."""
    FAILED = "failed"
    """No start converged (iteration limit, evaluation error, exception)."""


@dataclass
class SampleResult:
    """Everything stored for one sample; tensors are None unless the status allows them.

    u_opt: (N, nu) V; x_opt: (N+1, nx); du_dtheta: (N, nu, n_theta), input units per unit of θ;
    du0_dx0: (nu, nx), the first input's sensitivity to the initial state, input units per unit
    of state (the Sobolev label of the action network).
    """

    x0: np.ndarray
    status: SampleStatus
    ipopt_status: str
    iterations: int = 0
    starts_used: int = 0
    solve_time_s: float = 0.0
    cost: float | None = None
    sensitivity_time_s: float = 0.0
    kkt_residual: float | None = None
    licq: bool | None = None
    strict_complementarity: bool | None = None
    second_order: bool | None = None
    n_active: int | None = None
    n_weakly_active: int | None = None
    u_opt: np.ndarray | None = None
    x_opt: np.ndarray | None = None
    du_dtheta: np.ndarray | None = None
    du0_dx0: np.ndarray | None = None
    fd_checked: bool = False
    fd_max_rel_error: float | None = None
    """Of ∂u*/∂θ over the horizon against central differences in θ."""
    fd_x0_max_rel_error: float | None = None
    """Of ∂u*/∂x0 over the horizon against central differences in x0."""
    error: str | None = None
    """Exception text for status ``failed`` caused by an exception."""
    continued: bool = False
    """Solved from the previous sample's shifted solution (task sampling), not by multi-start."""
    multistart_cost: float | None = None
    """On a checked continued sample: the cost the full multi-start reaches from the same state,
    to count how often the continuation ends in a worse local optimum."""
    solver: str = "ipopt"
    """The NLP solver that found the kept solution (``ipopt`` or ``fatrop``; ``ipopt`` where the
    OCP's solver is fatrop and IPOPT's fallback found it)."""

    @property
    def fd_agrees(self) -> bool:
        """Checked, and both sensitivities (in θ and in x0) agree with finite differences."""
        errors = (self.fd_max_rel_error, self.fd_x0_max_rel_error)
        return self.fd_checked and all(e is not None and e <= FD_TOLERANCE for e in errors)


WORSE_OPTIMUM_TOL = 1e-3
"""A continued solve ended in a worse local optimum when the multi-start from the same state
reaches a cost lower by more than this × max(1, |cost|): a different optimum, not tolerance."""


def worse_optimum(cost: float, multistart_cost: float) -> bool:
    """Whether a continued solve's cost is a worse optimum than the multi-start's (see WORSE_OPTIMUM_TOL)."""
    return cost - multistart_cost > WORSE_OPTIMUM_TOL * max(1.0, abs(multistart_cost))


def sample_rng(seed: int, sample_index: int) -> np.random.Generator:
    """The generator of one sample (or of the episode starting at it), independent of every other's."""
    return np.random.default_rng(np.random.SeedSequence([seed, sample_index]))


def solve_sample(
    ocp: ParametricOcp, x0: np.ndarray, seed: int, check_fd: bool = False, theta: np.ndarray | None = None
) -> SampleResult:
    """Solve from x0 at θ (default θ_nom) by multi-start, compute ∂u*/∂θ and ∂u*/∂x0, optionally
    check both by finite differences. Never raises for numerical trouble: it is recorded in the status."""
    theta = ocp.system.theta_nominal if theta is None else np.asarray(theta, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    try:
        sol = solve_ocp(ocp, x0, theta, seed=seed)
    except Exception as exc:  # any solver crash is a per-sample status, not a shard failure
        error = f"{type(exc).__name__}: {exc}"
        return SampleResult(x0, SampleStatus.FAILED, "exception", error=error, solver=ocp.settings.solver)
    return label_solution(ocp, sol, check_fd)


def solve_sample_continued(
    ocp: ParametricOcp, x0: np.ndarray, seed: int, previous: OcpSolution | None, check_fd: bool = False
) -> tuple[SampleResult, OcpSolution | None]:
    """The sample at x0 (θ_nom), solved from ``previous`` (the solution one OCP interval earlier
    along the same run) shifted by one interval, and by the multi-start only where that fails or
    there is none; a checked continued sample also records the multi-start's cost
    (:func:`compare_with_multistart`). Returns the sample and its solution (None on an exception)."""
    theta = ocp.system.theta_nominal
    x0 = np.asarray(x0, dtype=float)
    sol = None
    try:
        if previous is not None and previous.converged:
            sol = solve_continued(ocp, x0, theta, previous)
        continued = sol is not None and sol.converged
        if not continued:
            sol = solve_ocp(ocp, x0, theta, seed=seed)
    except Exception as exc:  # any solver crash is a per-sample status, not a shard failure
        error = f"{type(exc).__name__}: {exc}"
        return SampleResult(x0, SampleStatus.FAILED, "exception", error=error, solver=ocp.settings.solver), None
    sample = label_solution(ocp, sol, check_fd)  # type: ignore[arg-type]
    sample.continued = continued
    if check_fd:
        compare_with_multistart(ocp, sample, seed)
    return sample, sol


def compare_with_multistart(ocp: ParametricOcp, sample: SampleResult, seed: int) -> None:
    """Record on a continued ok sample the cost the full multi-start reaches from its state (at
    θ_nom), so that the continuation's worse optima can be counted."""
    if not sample.continued or sample.status is not SampleStatus.OK:
        return
    full = solve_ocp(ocp, sample.x0, ocp.system.theta_nominal, seed=seed)
    sample.multistart_cost = full.cost if full.converged else None


def label_solution(ocp: ParametricOcp, sol: OcpSolution, check_fd: bool = False) -> SampleResult:
    """The sample of a solution however it was found (multi-start or continued from the step
    before): its status, ∂u*/∂θ and ∂u*/∂x0, and optionally their finite-difference check."""
    x0 = sol.x0
    if not sol.converged:
        statuses = {r.return_status for r in sol.starts}
        status = SampleStatus.INFEASIBLE if statuses == {"Infeasible_Problem_Detected"} else SampleStatus.FAILED
        return SampleResult(
            x0, status, sol.return_status, sol.iterations, sol.starts_used, sol.solve_time_s, solver=sol.solver
        )
    t0 = time.perf_counter()
    sens = compute_sensitivities(ocp, sol)
    sens_time = time.perf_counter() - t0
    xs, us, _ = ocp.layout.split(sol.w)
    status = SampleStatus.OK if sens.regular else SampleStatus.DEGENERATE
    result = SampleResult(
        x0,
        status,
        sol.return_status,
        sol.iterations,
        sol.starts_used,
        sol.solve_time_s,
        cost=sol.cost,
        sensitivity_time_s=sens_time,
        kkt_residual=sens.kkt_residual,
        licq=sens.licq,
        strict_complementarity=sens.strict_complementarity,
        second_order=sens.second_order,
        n_active=sens.n_active,
        n_weakly_active=sens.n_weakly_active,
        u_opt=us.copy(),
        x_opt=xs.copy(),
        du_dtheta=sens.du_dtheta if sens.regular else None,
        du0_dx0=sens.du_dx0[0].copy() if sens.regular else None,
        solver=sol.solver,
    )
    if check_fd and result.du_dtheta is not None:
        result.fd_checked = True
        in_theta = finite_difference_check(ocp, sol, result.du_dtheta, refine_above=FD_TOLERANCE)
        in_x0 = finite_difference_check_x0(ocp, sol, sens.du_dx0, refine_above=FD_TOLERANCE)
        result.fd_max_rel_error, result.fd_x0_max_rel_error = in_theta.max_rel_error, in_x0.max_rel_error
    return result
