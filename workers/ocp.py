"""The parametric OCP of a system as one CasADi NLP: multiple shooting with RK4 or Radau IIA
direct collocation, soft state limits with slacks, the initial state and θ as NLP parameters.

Decision vector w = [X (N+1)·nx | U N·nu | S N·n_soft | Z N·(d−1)·nx] (node states, inputs,
slacks, and, with collocation of degree d, the interior stage states of every interval; each
block row-major by node). With Radau points the last stage sits at the end of the interval, so
it is the next node state X_{k+1} itself and only d − 1 stages per interval are extra variables.
The RK4 discretisation has no Z block. Parameter vector p = [x0 (nx) | θ (n_theta)].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from workers.errors import InvalidInputError
from workers.structures import LqrResidualStructure
from workers.systems.base import OcpSettings, System

INTEGRATORS = ("rk4", "collocation")


def rk4_step(system: System, dt: float, substeps: int) -> ca.Function:
    """F(x, u, θ) → x⁺: ``substeps`` RK4 steps over ``dt`` seconds with u held constant."""
    x = ca.SX.sym("x", system.nx)
    u = ca.SX.sym("u", system.nu)
    th = ca.SX.sym("theta", system.n_theta)
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = system.dynamics(xk, u, th)
        k2 = system.dynamics(xk + h / 2 * k1, u, th)
        k3 = system.dynamics(xk + h / 2 * k2, u, th)
        k4 = system.dynamics(xk + h * k3, u, th)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, u, th], [xk], ["x", "u", "theta"], ["x_next"])


def radau_coefficients(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """(τ (d,), C (d+1, d)) of Radau IIA collocation of degree d on [0, 1].

    τ_1 < … < τ_d = 1 are the Radau points; with τ_0 = 0, C[r, j] = ℓ_r'(τ_{j+1}) is the
    derivative of the r-th Lagrange basis polynomial on (τ_0, …, τ_d) at collocation point j.
    The collocation equations of one interval of length h are Σ_r C[r, j] X_r = h f(X_{j+1}).
    """
    tau = np.array([0.0, *ca.collocation_points(degree, "radau")])
    c = np.zeros((degree + 1, degree))
    for r in range(degree + 1):
        basis = np.poly1d([1.0])
        for q in range(degree + 1):
            if q != r:
                basis *= np.poly1d([1.0, -tau[q]]) / (tau[r] - tau[q])
        c[r] = np.polyder(basis)(tau[1:])
    return tau[1:], c


def collocation_residual(system: System, dt: float, degree: int) -> ca.Function:
    """R(x, stages, u, θ) → dt · r(X_j, Σ_r C[r, j] X_r / dt, u; θ) for j = 1..d, stacked (d·nx,).

    r is the system's implicit dynamics (ẋ − f(x, u; θ) by default), so the equations say
    that the collocation polynomial's slope at each stage satisfies the ODE. x: (nx,) state at
    the start of the interval; stages: (nx, d) the stage states, the last of which is the state
    at its end.
    """
    _, c = radau_coefficients(degree)
    x = ca.SX.sym("x", system.nx)
    z = ca.SX.sym("stages", system.nx, degree)
    u = ca.SX.sym("u", system.nu)
    th = ca.SX.sym("theta", system.n_theta)
    points = [x] + [z[:, j] for j in range(degree)]
    res = []
    for j in range(degree):
        slope = sum(c[r, j] * points[r] for r in range(degree + 1))
        res.append(dt * system.implicit_dynamics(points[j + 1], slope / dt, u, th))
    return ca.Function("collocation", [x, z, u, th], [ca.vertcat(*res)], ["x", "stages", "u", "theta"], ["res"])


def radau_step(system: System, dt: float, degree: int) -> ca.Function:
    """F(x, u, θ) → x⁺: one Radau IIA step over dt (the OCP's collocation equations solved by
    Newton's method), for rollouts of guesses on the same discrete model the OCP uses."""
    res = collocation_residual(system, dt, degree)
    nx = system.nx
    zv = ca.SX.sym("stages", nx * degree)
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", system.nu)
    th = ca.SX.sym("theta", system.n_theta)
    g = ca.Function("g", [zv, x, u, th], [res(x, ca.reshape(zv, nx, degree), u, th)])
    newton = ca.rootfinder("radau_newton", "newton", g, {"abstol": 1e-12, "max_iter": 50, "error_on_fail": False})
    xm, um, tm = ca.MX.sym("x", nx), ca.MX.sym("u", system.nu), ca.MX.sym("theta", system.n_theta)
    stages = newton(ca.repmat(xm, degree, 1), xm, um, tm)
    return ca.Function("F", [xm, um, tm], [stages[-nx:]], ["x", "u", "theta"], ["x_next"])


@dataclass(frozen=True)
class VariableLayout:
    """Index ranges of the blocks of w and p."""

    nx: int
    nu: int
    n_theta: int
    horizon: int
    n_soft: int
    n_stages: int = 0
    """Interior collocation stages per interval (d − 1; 0 for RK4)."""

    @property
    def n_w(self) -> int:
        return self.c_slice.stop

    @property
    def x_slice(self) -> slice:
        return slice(0, (self.horizon + 1) * self.nx)

    @property
    def u_slice(self) -> slice:
        start = (self.horizon + 1) * self.nx
        return slice(start, start + self.horizon * self.nu)

    @property
    def s_slice(self) -> slice:
        start = self.u_slice.stop
        return slice(start, start + self.horizon * self.n_soft)

    @property
    def c_slice(self) -> slice:
        start = self.s_slice.stop
        return slice(start, start + self.horizon * self.n_stages * self.nx)

    @property
    def theta_slice(self) -> slice:
        return slice(self.nx, self.nx + self.n_theta)

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X (N+1, nx), U (N, nu), S (N, n_soft)) views of a decision vector."""
        w = np.asarray(w).ravel()
        return (
            w[self.x_slice].reshape(self.horizon + 1, self.nx),
            w[self.u_slice].reshape(self.horizon, self.nu),
            w[self.s_slice].reshape(self.horizon, self.n_soft),
        )

    def stages(self, w: np.ndarray) -> np.ndarray:
        """The interior collocation stage states (N, n_stages, nx) of a decision vector."""
        return np.asarray(w).ravel()[self.c_slice].reshape(self.horizon, self.n_stages, self.nx)

    def join(self, x: np.ndarray, u: np.ndarray, s: np.ndarray, c: np.ndarray | None = None) -> np.ndarray:
        """w from its blocks; c (N, n_stages, nx) is required when the layout has stages."""
        if c is None and self.n_stages:
            raise ValueError("this layout has collocation stages: pass c")
        blocks = [np.ravel(x), np.ravel(u), np.ravel(s)]
        return np.concatenate(blocks if c is None else [*blocks, np.ravel(c)])


def residual_band(system: System) -> tuple[np.ndarray, np.ndarray]:
    """(K (nu, nx), residual limit (nu,)) of the system's ``lqr_residual`` policy structure: the
    band |u − (−K x)| ≤ limit of :attr:`OcpSettings.bound_residual`."""
    structure = system.policy_structure
    if not isinstance(structure, LqrResidualStructure):
        raise InvalidInputError("options.bound_residual", "needs a system whose policy structure is lqr_residual")
    return structure.gain_matrix(system.nx), np.asarray(structure.residual_limit, dtype=float)


class ParametricOcp:
    """The NLP  min_w f(w, p)  s.t.  lbg ≤ g(w, p) ≤ ubg,  lbw ≤ w ≤ ubw  for one system.

    Builds the IPOPT solvers (cold and warm-started) and the derivative functions the
    sensitivity step needs; all are built lazily and once per instance.
    """

    def __init__(self, system: System, settings: OcpSettings | None = None) -> None:
        self.system = system
        self.settings = settings or system.ocp_settings
        st = self.settings
        if st.integrator not in INTEGRATORS:
            raise InvalidInputError("options.integrator", f"must be one of {', '.join(INTEGRATORS)}")
        collocation = st.integrator == "collocation"
        if collocation and int(st.collocation_degree) < 1:
            raise InvalidInputError("options.collocation_degree", "must be at least 1")
        degree = int(st.collocation_degree)
        n_stages = degree - 1 if collocation else 0
        self.layout = VariableLayout(
            system.nx, system.nu, system.n_theta, st.horizon, len(system.soft_limits), n_stages
        )
        if collocation:
            self.collocation_tau = radau_coefficients(degree)[0]
            self.step = radau_step(system, st.dt, degree)
        else:
            self.collocation_tau = np.zeros(0)
            self.step = rk4_step(system, st.dt, st.substeps)
        self._build()

    def _build(self) -> None:
        sys, st, lay = self.system, self.settings, self.layout
        n = st.horizon
        w = ca.SX.sym("w", lay.n_w)
        p = ca.SX.sym("p", sys.nx + sys.n_theta)
        x = ca.reshape(w[lay.x_slice], sys.nx, n + 1)
        u = ca.reshape(w[lay.u_slice], sys.nu, n)
        s = ca.reshape(w[lay.s_slice], lay.n_soft, n) if lay.n_soft else None
        x0, th = p[: sys.nx], p[sys.nx :]

        g = [x[:, 0] - x0]
        if st.integrator == "collocation":
            res = collocation_residual(sys, st.dt, int(st.collocation_degree))
            z = ca.reshape(w[lay.c_slice], sys.nx, n * lay.n_stages)
            for k in range(n):
                stages = ca.horzcat(z[:, k * lay.n_stages : (k + 1) * lay.n_stages], x[:, k + 1])
                g.append(res(x[:, k], stages, u[:, k], th))
            n_dyn = n * (lay.n_stages + 1) * sys.nx
        else:
            x_next = self.step.map(n)(x[:, :n], u, ca.repmat(th, 1, n))
            g.append(ca.vec(x[:, 1:] - x_next))
            n_dyn = n * sys.nx
        lbg = [np.zeros(sys.nx), np.zeros(n_dyn)]
        ubg = [np.zeros(sys.nx), np.zeros(n_dyn)]
        cost = 0
        for k in range(n):
            cost += sys.stage_cost(x[:, k], u[:, k])
        cost += sys.terminal_cost(x[:, n])
        for j, lim in enumerate(sys.soft_limits):
            # |x_i,k| ≤ L + s_k at nodes 1..N (node 0 is fixed by p)
            xi = x[lim.state_index, 1:].T
            sj = s[j, :].T
            g += [xi - sj, -xi - sj]
            lbg += [np.full(n, -np.inf)] * 2
            limits = np.full(n, lim.limit)
            if lim.terminal_limit is not None:
                limits[-1] = lim.terminal_limit
            ubg += [limits] * 2
            cost += st.slack_l1 * ca.sum1(sj) + st.slack_l2 * ca.sumsqr(sj)

        if st.bound_residual:
            # linear rows u_k + K x_k = r_k, one per node 0..N−1 (node 0: x_0 = p fixes u_fb)
            gain, limit = residual_band(sys)
            g.append(ca.vec(u + ca.mtimes(gain, x[:, :n])))
            lbg.append(np.tile(-limit, n))
            ubg.append(np.tile(limit, n))

        self.w_sym, self.p_sym = w, p
        self.f_expr, self.g_expr = cost, ca.vertcat(*g)
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        lbw = np.full(lay.n_w, -np.inf)
        ubw = np.full(lay.n_w, np.inf)
        lbw[lay.u_slice] = np.tile(sys.u_min, n)
        ubw[lay.u_slice] = np.tile(sys.u_max, n)
        lbw[lay.s_slice] = 0.0
        self.lbw, self.ubw = lbw, ubw
        self.n_g = self.g_expr.shape[0]

    def _ipopt_options(self, warm: bool) -> dict[str, object]:
        opts: dict[str, object] = {
            "ipopt.tol": self.settings.ipopt_tol,
            "ipopt.max_iter": self.settings.max_iter,
            "ipopt.max_wall_time": self.settings.max_wall_time,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.linear_solver": "mumps",
            "print_time": False,
            "error_on_fail": False,
        }
        if warm:
            opts.update(
                {
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.warm_start_bound_push": 1e-9,
                    "ipopt.warm_start_mult_bound_push": 1e-9,
                    "ipopt.mu_init": 1e-6,
                }
            )
        else:
            opts["ipopt.mu_strategy"] = "adaptive"
        return opts

    def _nlp(self) -> dict[str, ca.SX]:
        return {"x": self.w_sym, "p": self.p_sym, "f": self.f_expr, "g": self.g_expr}

    @cached_property
    def solver(self) -> ca.Function:
        """IPOPT from a cold start (used for the multi-start)."""
        return ca.nlpsol("ocp", "ipopt", self._nlp(), self._ipopt_options(warm=False))

    @cached_property
    def warm_solver(self) -> ca.Function:
        """IPOPT warm-started from a primal-dual point (finite-difference re-solves, closed loop)."""
        return ca.nlpsol("ocp_warm", "ipopt", self._nlp(), self._ipopt_options(warm=True))

    @cached_property
    def derivatives(self) -> ca.Function:
        """(w, p, lam_g) → (∇_w f, J_g, ∇²_ww L, ∇²_wp L, ∂g/∂p, g), p = [x0 | θ].

        L = f + lam_gᵀ g (the bound multipliers enter L linearly, so not its second derivatives).
        The p-columns cover x0 as well as θ, so one factorisation of the KKT matrix gives ∂w*/∂x0
        beside ∂w*/∂θ (see :attr:`OcpLayout.theta_slice` for the split).
        """
        lam_g = ca.SX.sym("lam_g", self.n_g)
        w, p = self.w_sym, self.p_sym
        lag = self.f_expr + ca.dot(lam_g, self.g_expr)
        grad_f = ca.gradient(self.f_expr, w)
        jac_g = ca.jacobian(self.g_expr, w)
        hess, grad_l = ca.hessian(lag, w)
        d2_wp = ca.jacobian(grad_l, p)
        dg_dp = ca.jacobian(self.g_expr, p)
        return ca.Function(
            "kkt_derivatives",
            [w, p, lam_g],
            [grad_f, jac_g, hess, d2_wp, dg_dp, self.g_expr],
            ["w", "p", "lam_g"],
            ["grad_f", "jac_g", "hess", "d2_wp", "dg_dp", "g"],
        )

    def rollout(self, x0: np.ndarray, u: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """States (N+1, nx) of the OCP's discrete model driven by inputs u (N, nu)."""
        xs = [np.asarray(x0, dtype=float)]
        for k in range(u.shape[0]):
            xs.append(np.asarray(self.step(xs[-1], u[k], theta)).ravel())
        return np.array(xs)

    def initial_point(
        self, x0: np.ndarray, u: np.ndarray, theta: np.ndarray, xs: np.ndarray | None = None
    ) -> np.ndarray:
        """A primal start w from a guess: the given states (or the rollout of u), slacks at the
        values those states need."""
        xs = self.rollout(x0, u, theta) if xs is None else np.asarray(xs, dtype=float)
        if not np.all(np.isfinite(xs)) or np.max(np.abs(xs)) > 1e3:
            xs = np.repeat(np.asarray(x0, dtype=float)[None, :], u.shape[0] + 1, axis=0)
        slacks = np.zeros((u.shape[0], self.layout.n_soft))
        for j, lim in enumerate(self.system.soft_limits):
            limits = np.full(u.shape[0], lim.limit)
            if lim.terminal_limit is not None:
                limits[-1] = lim.terminal_limit
            slacks[:, j] = np.maximum(np.abs(xs[1:, lim.state_index]) - limits, 0.0)
        return self.layout.join(xs, u, slacks, self.interpolated_stages(xs))

    def interpolated_stages(self, xs: np.ndarray) -> np.ndarray | None:
        """Stage states (N, n_stages, nx) on the straight line between consecutive node states
        (None without collocation): a start for the collocation variables from node states."""
        if not self.layout.n_stages:
            return None
        tau = self.collocation_tau[: self.layout.n_stages]
        return xs[:-1, None, :] + tau[None, :, None] * (xs[1:, None, :] - xs[:-1, None, :])

    def parameter_vector(self, x0: np.ndarray, theta: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(x0, dtype=float), np.asarray(theta, dtype=float)])
