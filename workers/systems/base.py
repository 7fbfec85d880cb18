"""What a controlled system is to paampc: named states, inputs and MPC parameters, CasADi
dynamics, the OCP's cost and constraints, the sampling region and a plant simulator."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np
from pydantic import Field

from workers.episode import EpisodeNoise
from workers.errors import InvalidInputError
from workers.settings import Bounded, JsonInt, Settings, overrides_of
from workers.structures import AmpcStructure, PolicyStructure
from workers.systems.defaults import BenchmarkSizes, CampaignRecipe, CampaignTargets, NetworkDefaults, StudyDefaults
from workers.tasks import EpisodeTask


@dataclass(frozen=True)
class Parameter:
    """One MPC parameter θ_j."""

    name: str
    """Identifier used everywhere (API, Parquet metadata, CLI ``--theta NAME=VALUE``)."""
    unit: str
    """SI unit of the value."""
    nominal: float
    """θ_nom,j: the value the MPC and the sensitivities are computed at."""
    bound: float
    """Half-width of the paper's range: random instances draw θ_j in nominal ± bound."""
    description: str
    """What the parameter means physically."""
    physical_min: float = -math.inf
    """Smallest physically meaningful value; a plant instance is clipped to it."""
    physical_max: float = math.inf
    """Largest physically meaningful value; a plant instance is clipped to it."""


@dataclass(frozen=True)
class SamplingRegion:
    """Axis-aligned box of initial states from which synthesis samples uniformly."""

    lower: tuple[float, ...]
    """Lower corner, one entry per state, in the state's units."""
    upper: tuple[float, ...]
    """Upper corner, one entry per state; strictly above ``lower``."""

    def validate(self, state_names: Sequence[str]) -> None:
        """Raise :class:`InvalidInputError` if the box does not fit the system's states."""
        n = len(state_names)
        if len(self.lower) != n or len(self.upper) != n:
            raise InvalidInputError("region", f"needs {n} lower and {n} upper values ({', '.join(state_names)})")
        for name, lo, hi in zip(state_names, self.lower, self.upper, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise InvalidInputError(f"region.{name}", "bounds must be finite")
            if not lo < hi:
                raise InvalidInputError(f"region.{name}", f"lower {lo} must be below upper {hi}")

    def contains(self, x: np.ndarray, margin: float = 0.0) -> bool:
        """x inside the box grown by ``margin`` times its half-widths on every side."""
        lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        pad = margin * (hi - lo) / 2
        return bool(np.all(x >= lo - pad) and np.all(x <= hi + pad))

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One state drawn uniformly in the box: (nx,) array."""
        return rng.uniform(np.asarray(self.lower), np.asarray(self.upper))


class OcpSettings(Settings):
    """Discretisation, cost and solver settings of a system's parametric OCP. A job may override
    those of :data:`SolverOverrides` (REST ``options``, e.g. ``paampc synth --bound-residual``)."""

    dt: float = Field(gt=0)
    """Control interval [s]; the input is held constant over it."""
    horizon: int = Field(ge=1)
    """N: number of control intervals in the prediction horizon."""
    substeps: int = Field(2, ge=1)
    """RK4 steps per control interval in the OCP's integrator (``integrator`` rk4)."""
    integrator: Literal["rk4", "collocation"] = "rk4"
    """How the OCP discretises the dynamics: ``rk4`` (explicit, ``substeps`` steps per
    interval, the states at the nodes only) or ``collocation`` (Radau IIA direct collocation,
    one collocation polynomial per interval whose stage states are decision variables: stiff-safe)."""
    collocation_degree: int = Field(2, ge=1)
    """Radau IIA stages per interval (``integrator`` collocation); order 2·degree − 1."""
    slack_l1: float = Field(1e2, ge=0)
    """Weight of the L1 penalty on soft state-limit violations (exact penalty)."""
    slack_l2: float = Field(1e4, ge=0)
    """Weight of the quadratic penalty on soft state-limit violations."""
    solver: Literal["ipopt", "fatrop"] = "ipopt"
    """The NLP solver. ``ipopt``: IPOPT with MUMPS on the OCP as laid out. ``fatrop``: FATROP, an
    interior-point solver that exploits the OCP's stage structure, on the same NLP in stage order
    (with collocation, the last Radau point lifted to a copy; warm starts from the primal point with
    a small barrier); its solution is mapped back, so the sensitivities do not depend on the solver.
    Where FATROP does not converge, IPOPT repeats that call from the same start, and every sample
    records the solver that found it. ``ipopt_tol`` and ``max_iter`` apply to both."""
    compiled: bool = True
    """Compile the NLP's functions to C, once per machine into a cache of shared libraries that
    every later worker process loads (:mod:`workers.compiled`; ``PAAMPC_COMPILED_CACHE``, default
    ~/.cache/paampc/compiled): the same solutions and iterations, a multi-start 1.4× (wheelbot,
    FATROP) to 1.9× (cartpole, IPOPT) faster (bench/solvers.py --jit). The first solve of an NLP
    on a machine compiles it (cartpole 35 s, wheelbot 2–4 min a solver). Needs a C compiler;
    without one, or where the cache cannot be written, interpreted."""
    ipopt_tol: float = Field(1e-10, ge=1e-14, le=1e-6)
    """IPOPT's ``tol`` (FATROP's too): tight, because sensitivities read the active set off the solution."""
    max_iter: JsonInt = Field(400, ge=5, le=5000)
    """IPOPT's ``max_iter`` per start (FATROP's too)."""
    continued_max_iter: Bounded(1, 5000) | None = None
    """Iteration cap of a continued solve's first attempt, the warm start from the previous
    control step's solution (FATROP's call and IPOPT's primal-dual repeat each): a warm start that
    has not converged by then goes on to the homotopy. None: ``max_iter``. On the wheelbot's turns
    converging warm starts take ≤ 18 iterations and failing ones all of ``max_iter``
    (docs/synthesis.md, "Continuation")."""
    max_wall_time: float = Field(60.0, gt=0)
    """IPOPT's ``max_wall_time`` per start [s]: a solve that hangs ends as a failed start
    (status ``Maximum_WallTime_Exceeded``, recorded with the sample) instead of holding its worker."""
    starts: JsonInt = Field(4, ge=1, le=32)
    """Maximum number of initial guesses tried per sample (deterministic multi-start)."""
    agree_tol: float = Field(1e-6, gt=0)
    """Relative cost difference under which two starts count as the same local optimum;
    once ``min_agreeing`` starts agree on the best cost, the remaining starts are skipped."""
    min_agreeing: int = Field(2, ge=1)
    """Number of starts that must find the best cost before multi-start stops early."""
    bound_residual: bool = False
    """Plan every input within the band the robot can apply around its feedback:
    |u_k − u_fb(x_k)| ≤ residual_limit for the system's ``lqr_residual`` policy structure (the OCP
    over r_k = u_k − u_fb(x_k), the LQR inside the prediction), so that u*_0 − u_fb(x_0) and its
    sensitivities are exactly what the structure's clipped correction can reproduce (systems with
    an lqr_residual policy structure only)."""

    def as_dict(self) -> dict[str, float | int | str | bool]:
        return self.model_dump()


SolverOverrides = overrides_of(
    OcpSettings,
    ("solver", "compiled", "starts", "max_iter", "continued_max_iter", "ipopt_tol", "bound_residual"),
    "Overrides of the system's OCP solver settings a synthesis job may make (REST options).",
)
"""The fields of :class:`OcpSettings` a synthesis job may override (REST ``options``)."""


@dataclass(frozen=True)
class SoftStateLimit:
    """|x_i| ≤ limit, softened with a non-negative slack per node."""

    state_index: int
    limit: float
    terminal_limit: float | None = None
    """A tighter (or looser) limit at the terminal node N, as a soft terminal constraint;
    None: ``limit`` there too."""


class System(ABC):
    """A controlled system with parametric dynamics ẋ = f(x, u; θ), and everything the pipeline
    needs of it: its OCP, sampling region, episode task, networks, study and benchmark sizes.
    Register a subclass through the ``paampc.systems`` entry points (:mod:`workers.systems`)."""

    name: str
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    parameters: tuple[Parameter, ...]
    u_min: tuple[float, ...]
    u_max: tuple[float, ...]
    soft_limits: tuple[SoftStateLimit, ...] = ()
    default_region: SamplingRegion
    ocp_settings: OcpSettings
    angle_states: tuple[int, ...] = ()
    """Indices of states that are angles (periodic, 2π)."""
    plant_integrator: str = "rk4"
    """How :class:`workers.plant.Plant` simulates: ``rk4`` (fixed step) or ``cvodes``
    (adaptive BDF, for stiff dynamics)."""
    plant_sim_dt: float = 0.005
    """RK4 step of the simulated plant [s] (the control interval is split into steps of at most this)."""
    plant_jit: bool = False
    """Compile the plant's RK4 step to machine code (CasADi JIT, a C compiler at run time; falls
    back to CasADi's virtual machine without one): for plants whose episodes dominate a study."""
    symmetries: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...] = ()
    """Reflections (state signs (nx,), input signs (nu,)) that leave the whole OCP invariant
    (dynamics for every θ, cost, constraints): u*(S s; θ) = S_u u*(s; θ), hence also
    ∂u*/∂θ(S s) = S_u ∂u*/∂θ(s). Training adds the mirror images of its samples."""
    free_states: tuple[int, ...] = ()
    """States u* does not depend on (cyclic and absent from cost and constraints). Training
    redraws them in the mirror images, so that the networks learn to ignore them."""
    policy_structure: PolicyStructure = AmpcStructure()
    """The structure around the networks of the system's policies, what its robot runs (a
    training's default ``structure`` "system"): the plain AMPC, or e.g. the robot's own feedback
    plus the networks' bounded residual (:class:`workers.model_card.LqrResidualStructure`)."""
    policy_dt: float | None = None
    """Period [s] at which the robot evaluates a policy of :attr:`policy_structure`, the input held
    in between (the card's ``control_dt``); None: the OCP's dt."""
    networks: NetworkDefaults
    """The networks a training gets where its request leaves them unset."""
    study: StudyDefaults
    """A study's settings where its request leaves them unset."""
    episode_noise: EpisodeNoise = EpisodeNoise()
    """The randomness of one of its robots' episodes, which a simulated robot applies unless
    told to run deterministically; the default: none."""
    benchmark: BenchmarkSizes
    """Sizes of ``bench/synthesis.py`` for the system."""
    campaign_recipe: CampaignRecipe = CampaignRecipe()
    """How a campaign's rounds label and train where its request leaves them unset."""
    campaign_targets: CampaignTargets = CampaignTargets()
    """When a campaign's policy is worth tuning, where its request leaves them unset."""

    @property
    def nx(self) -> int:
        return len(self.state_names)

    @property
    def nu(self) -> int:
        return len(self.input_names)

    @property
    def n_theta(self) -> int:
        return len(self.parameters)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def theta_nominal(self) -> np.ndarray:
        """θ_nom: (n_theta,) array in the order of :attr:`parameters`."""
        return np.array([p.nominal for p in self.parameters])

    @property
    def theta_bound(self) -> np.ndarray:
        """Half-widths of the paper's parameter ranges: (n_theta,) array."""
        return np.array([p.bound for p in self.parameters])

    @abstractmethod
    def dynamics(self, x: ca.SX, u: ca.SX, theta: ca.SX) -> ca.SX:
        """Continuous-time ẋ = f(x, u; θ) as CasADi symbols: (nx,) expression."""

    def implicit_dynamics(self, x: ca.SX, xdot: ca.SX, u: ca.SX, theta: ca.SX) -> ca.SX:
        """r(x, ẋ, u; θ) = 0 exactly when ẋ = f(x, u; θ): (nx,) expression, used by collocation.

        The default is ẋ − f. A mechanical system can return its equations of motion in
        implicit form instead, M(q) q̈ + h(q, q̇, u) (scaled), which avoids the symbolic M⁻¹."""
        return xdot - self.dynamics(x, u, theta)

    @abstractmethod
    def task(self) -> EpisodeTask:
        """The fine-tuning episode (start, length, setpoints, crash, reward, success) that the
        simulated robot, closed-loop validation and simulation studies run."""

    @abstractmethod
    def stage_cost(self, x: ca.SX, u: ca.SX) -> ca.SX:
        """OCP stage cost ℓ(x, u) per control interval (scalar expression)."""

    @abstractmethod
    def terminal_cost(self, x: ca.SX) -> ca.SX:
        """OCP terminal cost V_f(x_N) (scalar expression)."""

    def initial_guesses(
        self,
        x0: np.ndarray,
        rng: np.random.Generator,
        count: int,
        step: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """``count`` starts (U (N, nu), X (N+1, nx) or None) for the solver, deterministic in ``rng``.

        X None means: roll the OCP's model out from x0 under U. ``step(x, u)`` is the OCP's
        discrete model at θ_nom, for guesses that are rollouts of a heuristic controller. The default: zero input first,
        then uniform random inputs within half the bounds.
        """
        n = self.ocp_settings.horizon
        lo, hi = np.asarray(self.u_min), np.asarray(self.u_max)
        guesses: list[tuple[np.ndarray, np.ndarray | None]] = [(np.zeros((n, self.nu)), None)]
        while len(guesses) < count:
            guesses.append((rng.uniform(0.5 * lo, 0.5 * hi, size=(n, self.nu)), None))
        return guesses[:count]

    def homotopy(self, theta: np.ndarray) -> list[np.ndarray]:
        """Parameter vectors of ever harder OCPs that end at θ: the solver solves the first from
        each initial guess and every next one warm-started from the last solution (a
        continuation). The default, [θ], solves the OCP at θ directly."""
        return [np.asarray(theta, dtype=float)]

    def theta_from_mapping(self, values: Mapping[str, float] | None) -> np.ndarray:
        """θ as an array from ``{name: value}`` overrides of the nominal values."""
        theta = self.theta_nominal.copy()
        names = self.parameter_names
        for key, value in (values or {}).items():
            if key not in names:
                raise InvalidInputError(f"theta.{key}", f"unknown parameter; {self.name} has {', '.join(names)}")
            if not math.isfinite(value):
                raise InvalidInputError(f"theta.{key}", "must be a finite number")
            theta[names.index(key)] = float(value)
        return theta

    def physical_theta(self, theta: np.ndarray) -> np.ndarray:
        """θ clipped to physically meaningful values, as a plant instance uses it."""
        lo = np.array([p.physical_min for p in self.parameters])
        hi = np.array([p.physical_max for p in self.parameters])
        return np.clip(theta, lo, hi)

    def random_instance(self, rng: np.random.Generator) -> np.ndarray:
        """True parameters of a random plant: uniform in θ_nom ± bound, physically clipped."""
        return self.physical_theta(
            rng.uniform(self.theta_nominal - self.theta_bound, self.theta_nominal + self.theta_bound)
        )

    def validate_state(self, x0: Sequence[float], field_name: str = "x0") -> np.ndarray:
        arr = np.asarray(x0, dtype=float)
        if arr.shape != (self.nx,):
            raise InvalidInputError(
                field_name, f"needs {self.nx} values ({', '.join(self.state_names)}), got {arr.size}"
            )
        if not np.all(np.isfinite(arr)):
            raise InvalidInputError(field_name, "values must be finite")
        return arr

    def metadata(self) -> dict[str, object]:
        """Description stored with datasets and models."""
        return {
            "system": self.name,
            "state_names": list(self.state_names),
            "state_units": list(self.state_units),
            "input_names": list(self.input_names),
            "input_units": list(self.input_units),
            "parameter_names": list(self.parameter_names),
            "parameter_units": [p.unit for p in self.parameters],
            "theta_nominal": self.theta_nominal.tolist(),
            "theta_bound": self.theta_bound.tolist(),
            "u_min": list(self.u_min),
            "u_max": list(self.u_max),
        }
