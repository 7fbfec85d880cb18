"""The parametric OCP of a system as one CasADi NLP: multiple shooting with RK4 or Radau IIA
direct collocation, soft state limits with slacks, the initial state and θ as NLP parameters.

Decision vector w = [X (N+1)·nx | U N·nu | S N·n_soft | Z N·(d−1)·nx] (node states, inputs,
slacks, and, with collocation of degree d, the interior stage states of every interval; each
block row-major by node). With Radau points the last stage sits at the end of the interval, so
it is the next node state X_{k+1} itself and only d − 1 stages per interval are extra variables.
The RK4 discretisation has no Z block. Parameter vector p = [x0 (nx) | θ (n_theta)].

This layout is the one every solution is stored and differentiated in. A structure-exploiting
solver (``OcpSettings.solver`` fatrop) solves the same NLP in stage order (:class:`StagewiseNlp`,
lifted with collocation), and its solution is mapped back to this layout.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from workers.compiled import compiled_nlpsol
from workers.errors import InvalidInputError
from workers.structures import LqrResidualStructure
from workers.systems.base import OcpSettings, System

INTEGRATORS = ("rk4", "collocation")
SOLVERS = ("ipopt", "fatrop")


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
        if st.solver not in SOLVERS:
            raise InvalidInputError("options.solver", f"must be one of {', '.join(SOLVERS)}")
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
        z = ca.reshape(w[lay.c_slice], sys.nx, n * lay.n_stages) if lay.n_stages else None
        rows = self._constraint_rows(x, u, s, z, x[:, 1:], p)
        # the original order: initial state | dynamics of every interval | per soft limit, its
        # upper rows of nodes 1..N then its lower rows | the residual band of nodes 0..N−1
        order = [("init", 0)] + [("dyn", k) for k in range(n)]
        order += [("soft", j, sign, k) for j in range(lay.n_soft) for sign in (1, -1) for k in range(1, n + 1)]
        order += [("band", k) for k in range(n) if ("band", k) in rows]
        g, lbg, ubg = (ca.vertcat(*[rows[key][0] for key in order]), *self._bounds_of(rows, order))
        self.row_keys = order
        """The constraint group of each block of g, in g's order (see :meth:`_constraint_rows`)."""

        self.w_sym, self.p_sym = w, p
        self.f_expr, self.g_expr = self._cost(x, u, s), g
        self.lbg, self.ubg = lbg, ubg
        lbw = np.full(lay.n_w, -np.inf)
        ubw = np.full(lay.n_w, np.inf)
        lbw[lay.u_slice] = np.tile(sys.u_min, n)
        ubw[lay.u_slice] = np.tile(sys.u_max, n)
        lbw[lay.s_slice] = 0.0
        self.lbw, self.ubw = lbw, ubw
        self.n_g = self.g_expr.shape[0]

    def _cost(self, x: ca.SX, u: ca.SX, s: ca.SX | None) -> ca.SX:
        """The objective: stage costs, terminal cost, the slacks' L1 and L2 penalties."""
        sys, st = self.system, self.settings
        n = st.horizon
        cost = 0
        for k in range(n):
            cost += sys.stage_cost(x[:, k], u[:, k])
        cost += sys.terminal_cost(x[:, n])
        for j in range(self.layout.n_soft):
            cost += st.slack_l1 * ca.sum1(s[j, :].T) + st.slack_l2 * ca.sumsqr(s[j, :])
        return cost

    def _constraint_rows(
        self, x: ca.SX, u: ca.SX, s: ca.SX | None, z: ca.SX | None, ends: ca.SX, p: ca.SX
    ) -> dict[tuple, tuple[ca.SX, np.ndarray, np.ndarray]]:
        """Every constraint block {key: (expr, lower, upper)} from the decision blocks x (nx, N+1),
        u (nu, N), s (n_soft, N), z (nx, N·n_stages) and ``ends`` (nx, N), the state at the end of
        each interval as the collocation equations see it (x_{k+1} itself, or its lifted copy e_k).

        Keys: ("init", 0) x_0 − x0 = 0; ("dyn", k) interval k's dynamics (RK4: x_{k+1} − F(x_k,
        u_k); collocation: its d·nx equations); ("soft", j, ±1, k) ±x_i,k − s_{k−1} ≤ limit of soft
        limit j at node k = 1..N; ("band", k) u_k + K x_k within the residual band."""
        sys, st, lay = self.system, self.settings, self.layout
        n, nx = st.horizon, sys.nx
        x0, th = p[:nx], p[nx:]
        zero = np.zeros(nx)
        rows: dict[tuple, tuple[ca.SX, np.ndarray, np.ndarray]] = {("init", 0): (x[:, 0] - x0, zero, zero)}
        if st.integrator == "collocation":
            res = collocation_residual(sys, st.dt, int(st.collocation_degree))
            m = lay.n_stages
            for k in range(n):
                stages = ca.horzcat(z[:, k * m : (k + 1) * m], ends[:, k]) if m else ends[:, k]
                eq = np.zeros((m + 1) * nx)
                rows[("dyn", k)] = (res(x[:, k], stages, u[:, k], th), eq, eq)
        else:
            x_next = self.step.map(n)(x[:, :n], u, ca.repmat(th, 1, n))
            for k in range(n):
                rows[("dyn", k)] = (x[:, k + 1] - x_next[:, k], zero, zero)
        for j, lim in enumerate(sys.soft_limits):
            for k in range(1, n + 1):
                limit = lim.terminal_limit if (k == n and lim.terminal_limit is not None) else lim.limit
                xi, sj = x[lim.state_index, k], s[j, k - 1]
                for sign in (1, -1):
                    rows[("soft", j, sign, k)] = (sign * xi - sj, np.array([-np.inf]), np.array([limit]))
        if st.bound_residual:
            # linear rows u_k + K x_k = r_k, one per node 0..N−1 (node 0: x_0 = p fixes u_fb)
            gain, limit = residual_band(sys)
            for k in range(n):
                rows[("band", k)] = (u[:, k] + ca.mtimes(gain, x[:, k]), -limit, limit)
        return rows

    @staticmethod
    def _bounds_of(rows: dict, order: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
        return (
            np.concatenate([np.ravel(rows[key][1]) for key in order]),
            np.concatenate([np.ravel(rows[key][2]) for key in order]),
        )

    @cached_property
    def stagewise(self) -> StagewiseNlp:
        """The same NLP in stage order for a structure-exploiting solver (FATROP)."""
        return StagewiseNlp(self)

    def _ipopt_options(self, warm: bool, max_iter: int | None = None) -> dict[str, object]:
        opts: dict[str, object] = {
            "ipopt.tol": self.settings.ipopt_tol,
            "ipopt.max_iter": max_iter or self.settings.max_iter,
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
        """IPOPT from a cold start (the multi-start's with ``solver`` ipopt, the fallback with fatrop)."""
        return self._nlpsol("ocp", "ipopt", self._nlp(), self._ipopt_options(warm=False))

    @cached_property
    def warm_solver(self) -> ca.Function:
        """IPOPT warm-started from a primal-dual point (finite-difference re-solves, closed loop)."""
        return self._nlpsol("ocp_warm", "ipopt", self._nlp(), self._ipopt_options(warm=True))

    @cached_property
    def continued_solver(self) -> ca.Function:
        """:attr:`warm_solver` with ``continued_max_iter`` iterations (a continued solve's first attempt)."""
        cap = self.settings.continued_max_iter
        if cap is None:
            return self.warm_solver
        return self._nlpsol("ocp_continued", "ipopt", self._nlp(), self._ipopt_options(warm=True, max_iter=cap))

    def _fatrop_options(self, warm: bool, max_iter: int | None = None) -> dict[str, object]:
        st = self.settings
        fatrop: dict[str, object] = {
            "tol": st.ipopt_tol,
            "max_iter": max_iter or st.max_iter,
            "print_level": 0,
            # no early exit at FATROP's looser acceptable level: the active set must be clear
            "acceptable_iter": (max_iter or st.max_iter) + 1,
        }
        if warm:
            # CasADi hands FATROP the primal start only; with its default barrier and bound push
            # a warm start moves far off it (issue 27: 33–41 % success, with these 100 %)
            fatrop.update({"mu_init": 1e-6, "bound_push": 1e-9, "bound_frac": 1e-9})
        return {
            "structure_detection": "auto",
            "equality": self.stagewise.equality,
            "fatrop": fatrop,
            "print_time": False,
            "error_on_fail": False,
        }

    def _nlpsol(self, name: str, plugin: str, nlp: dict[str, ca.SX], options: dict[str, object]) -> ca.Function:
        return (compiled_nlpsol if self.settings.compiled else ca.nlpsol)(name, plugin, nlp, options)

    @cached_property
    def fatrop_solver(self) -> ca.Function:
        """FATROP on :attr:`stagewise` from a cold primal start."""
        return self._nlpsol("ocp_fatrop", "fatrop", self.stagewise.nlp(), self._fatrop_options(warm=False))

    @cached_property
    def fatrop_warm_solver(self) -> ca.Function:
        """FATROP on :attr:`stagewise` warm-started from a primal point (small barrier and bound push)."""
        return self._nlpsol("ocp_fatrop_warm", "fatrop", self.stagewise.nlp(), self._fatrop_options(warm=True))

    @cached_property
    def fatrop_continued_solver(self) -> ca.Function:
        """:attr:`fatrop_warm_solver` with ``continued_max_iter`` iterations (a continued solve's first attempt)."""
        cap = self.settings.continued_max_iter
        if cap is None:
            return self.fatrop_warm_solver
        options = self._fatrop_options(warm=True, max_iter=cap)
        return self._nlpsol("ocp_fatrop_continued", "fatrop", self.stagewise.nlp(), options)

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


class StagewiseNlp:
    """The OCP's NLP with its variables and constraints in stage order, the form a
    structure-exploiting OCP solver (FATROP, ``structure_detection`` auto) accepts, and the maps
    between it and :class:`ParametricOcp`'s layout.

    Stage k = (x_k, u_k, s_{k−1}, z_k, e_k): the node state, then the stage's "controls": the
    input, the slacks of node k (k ≥ 1), the interior collocation stages of interval k and, with
    collocation, e_k, a copy of the interval's last Radau point. The Radau equations read the end
    of the interval as e_k and the dynamics of stage k close the gap, x_{k+1} − e_k = 0 (the
    solver needs every stage's coupling to the next in that explicit form; the wheelbot: 1,450
    → 2,050 variables). RK4 needs no lift: its dynamics are x_{k+1} − F(x_k, u_k). The
    constraints of stage k are [dynamics_k; path_k], path_k = [the collocation equations of
    interval k; x_0 − x0 at stage 0; node k's soft limits; its residual band].

    At a KKT point e_k = x_{k+1}, and the multipliers of the Radau equations and of every other
    row are those of the same rows of the original NLP (the gap rows' multipliers are the Radau
    rows' derivative w.r.t. e_k, which the original folds into x_{k+1}'s stationarity): dropping
    e_k and the gap rows maps a stage-order primal-dual solution onto the original layout
    exactly, and the sensitivities are computed from that (:mod:`workers.sensitivity`),
    whichever solver found it.
    """

    def __init__(self, ocp: ParametricOcp) -> None:
        self.ocp = ocp
        sys, st, lay = ocp.system, ocp.settings, ocp.layout
        n, nx, nu, ns, m = st.horizon, sys.nx, sys.nu, lay.n_soft, lay.n_stages
        self.lifted = st.integrator == "collocation"
        w_pos = np.zeros(lay.n_w, dtype=int)
        e_pos = np.zeros((n, nx), dtype=int)
        stage_sizes = []
        pos = 0

        def take(start: int, count: int) -> None:
            nonlocal pos
            w_pos[start : start + count] = np.arange(pos, pos + count)
            pos += count

        for k in range(n + 1):
            first = pos
            take(lay.x_slice.start + k * nx, nx)
            if k < n:
                take(lay.u_slice.start + k * nu, nu)
            if k >= 1 and ns:
                take(lay.s_slice.start + (k - 1) * ns, ns)
            if k < n and m:
                take(lay.c_slice.start + k * m * nx, m * nx)
            if k < n and self.lifted:
                e_pos[k] = np.arange(pos, pos + nx)
                pos += nx
            stage_sizes.append(pos - first)
        self.n_w = pos
        self.w_pos = w_pos
        """Position in the stage-order vector of each entry of the original w."""
        self.e_pos = e_pos.ravel() if self.lifted else np.zeros(0, dtype=int)
        """Positions of the lifted copies e_k (N·nx, node-major; empty without collocation)."""
        self.stage_sizes = stage_sizes

        ws = ca.SX.sym("ws", self.n_w)
        view = ws[w_pos.tolist()]
        x = ca.reshape(view[lay.x_slice], nx, n + 1)
        u = ca.reshape(view[lay.u_slice], nu, n)
        s = ca.reshape(view[lay.s_slice], ns, n) if ns else None
        z = ca.reshape(view[lay.c_slice], nx, n * m) if m else None
        e = ca.reshape(ws[self.e_pos.tolist()], nx, n) if self.lifted else None
        p = ocp.p_sym
        rows = ocp._constraint_rows(x, u, s, z, e if self.lifted else x[:, 1:], p)
        if self.lifted:
            zero = np.zeros(nx)
            for k in range(n):
                rows[("lift", k)] = (x[:, k + 1] - e[:, k], zero, zero)
        order: list[tuple] = []
        for k in range(n + 1):
            if k < n:
                order.append(("lift", k) if self.lifted else ("dyn", k))
                if self.lifted:
                    order.append(("dyn", k))
            if k == 0:
                order.append(("init", 0))
            order += [("soft", j, sign, k) for j in range(ns) for sign in (1, -1) if k >= 1]
            if ("band", k) in rows:
                order.append(("band", k))
        offsets, at = {}, 0
        for key in order:
            offsets[key] = at
            at += rows[key][0].shape[0]
        g_pos = [np.arange(offsets[key], offsets[key] + rows[key][0].shape[0]) for key in ocp.row_keys]
        self.g_pos = np.concatenate(g_pos)
        """Row of the stage-order g of each row of the original g."""
        self.w_sym = ws
        self.g_expr = ca.vertcat(*[rows[key][0] for key in order])
        self.f_expr = ocp._cost(x, u, s)
        self.lbg, self.ubg = ocp._bounds_of(rows, order)
        self.n_g = self.g_expr.shape[0]

    @property
    def equality(self) -> list[bool]:
        """Which rows of the stage-order g are equalities (FATROP's ``equality`` option)."""
        return (self.lbg == self.ubg).tolist()

    def nlp(self) -> dict[str, ca.SX]:
        return {"x": self.w_sym, "p": self.ocp.p_sym, "f": self.f_expr, "g": self.g_expr}

    def to_stage(self, w: np.ndarray) -> np.ndarray:
        """A primal point of the original layout in stage order (e_k = x_{k+1})."""
        w = np.asarray(w, dtype=float).ravel()
        ws = np.zeros(self.n_w)
        ws[self.w_pos] = w
        if self.lifted:
            ws[self.e_pos] = w[self.ocp.layout.x_slice][self.ocp.system.nx :]
        return ws

    def bounds(self) -> dict[str, np.ndarray]:
        """lbx, ubx, lbg, ubg in stage order from the OCP's current bounds (the copies e_k are free,
        the gap rows equalities)."""
        lbx, ubx = np.full(self.n_w, -np.inf), np.full(self.n_w, np.inf)
        lbx[self.w_pos], ubx[self.w_pos] = self.ocp.lbw, self.ocp.ubw
        lbg, ubg = self.lbg.copy(), self.ubg.copy()
        lbg[self.g_pos], ubg[self.g_pos] = self.ocp.lbg, self.ocp.ubg
        return {"lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}

    def from_stage(self, ws: np.ndarray, lam_g: np.ndarray, lam_x: np.ndarray) -> tuple[np.ndarray, ...]:
        """(w, lam_g, lam_x) in the original layout from a stage-order primal-dual point."""
        ws, lam_g, lam_x = (np.asarray(a, dtype=float).ravel() for a in (ws, lam_g, lam_x))
        return ws[self.w_pos], lam_g[self.g_pos], lam_x[self.w_pos]
