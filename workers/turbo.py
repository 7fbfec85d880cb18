"""TuRBO-1 (Eriksson et al., 2019) as the paper uses it, in the unit cube: one trust region
around the best point, shaped by the GP's ARD lengthscales, Thompson sampling on Sobol
candidates, success/failure counters that grow and shrink it. Beyond the paper, for a robot's
noisy rewards with plateaus of failed episodes: a small Sobol design around the initial point
before the GP decides, the whole box while nothing has left the plateau, and (optionally) the
posterior mean as the region's centre and crashes as a constraint. Several robots at once get
a batch from one GP fit (batch Thompson sampling). Also the Sobol baseline.

Everything is a pure function of (observations, pending points, state, seed), so a study is
rebuilt exactly from its stored trials.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator

from workers.settings import Bounded, JsonInt, Settings


class TurboOptions(Settings):
    """TuRBO's knobs a study may set; defaults are BoTorch's tutorial values unless the paper says
    otherwise, and the plateau handling and the design as measured on the noisy cartpole study
    (``bench/simulation_study.py``): n_init 4 and widen_when_flat put TuRBO ahead of Sobol after
    5, 10 and 20 episodes; the centre and L_init 0.8 made no or a worse difference."""

    length_init: float = Field(0.8, gt=0, le=1.6)
    """Initial base side length L of the trust region in the unit cube (a system's study sets its own)."""
    length_min: float = Field(0.5**7, gt=0, le=1.6)
    """Below this the region has collapsed onto a local optimum."""
    length_max: float = Field(1.6, gt=0, le=1.6)
    """Largest side length L (the whole box and more)."""
    success_tolerance: JsonInt = Field(3, ge=1, le=100)
    """Consecutive improvements that double L (the paper's original code: 3)."""
    failure_tolerance: Bounded(1, 100) | None = None
    """Consecutive non-improvements that halve L; None: ceil(max(4, d))."""
    n_candidates: Bounded(16, 100_000) | None = None
    """Sobol candidates per step; None: min(5000, max(2000, 200 d))."""
    noise_min: float = Field(1e-6, gt=0, le=10)
    """Lower bound of the GP's noise variance on standardised rewards."""
    noise_max: float = Field(0.1, gt=0, le=10, validate_default=True)
    """Upper bound of the GP's noise variance, above noise_min (rewards measured on a robot are
    noisy; BoTorch's tutorial uses 1e-3)."""
    restart_on_collapse: bool = False
    """A fresh region at length_init once L < length_min; the paper lets the region collapse."""
    n_init: Bounded(0, 64) = 4
    """Points of a scrambled Sobol design in the initial region around the initial point,
    suggested right after it and before the GP decides; their rewards move no counter."""
    centre: Literal["observed", "mean"] = "observed"
    """Where the region is centred: ``observed`` (the best observed reward, TuRBO's rule) or
    ``mean`` (the observed point of highest posterior mean, which one lucky noisy episode does
    not move)."""
    widen_when_flat: bool = True
    """While every reward so far lies on the plateau (the failure reward: nothing worked yet), the
    region is the whole box (length_max), a global search instead of failures that shrink it onto
    the plateau; the first reward off it restarts the region at length_init around that point."""
    crashes: Literal["reward", "constraint"] = "reward"
    """How a crashed episode enters: ``reward`` (its failure reward, in the reward GP) or
    ``constraint`` (the reward GP on the episodes that did not crash, a second GP on the crash
    indicator, candidates sampled feasible first: SCBO's constrained Thompson sampling)."""

    head_start: Literal["residual", "kernel"] = "kernel"
    """How a head start's source trials (``warm_start``) enter: ``kernel`` (the source GP's kernel,
    noise and reward scale are the study's GP's, fixed, and only its constant mean is the study's
    own: the source says how the reward varies with θ, not where it is best; a pre-trained GP
    prior as in HyperBO, without its mean) or ``residual`` (a GP on them is the prior mean of the
    study's reward, and the study's own GP models what differs). ``kernel`` was ahead of
    ``residual`` from both sources after 5, 10 and 20 episodes on the cartpole, where the best θ
    moves with the plant (docs/tuning.md)."""
    max_crashes: Bounded(0, 100_000) | None = None
    """Crashed episodes the study may spend (hardware that falls over is a budget); None: no
    budget. Once as many trials were told as crashed, suggestions stay where no crash was seen:
    the reward GP on the episodes that ran and the constraint GP on the crash indicator decide
    (SCBO, as ``crashes = "constraint"``), the initial design ends, and the region is centred on
    the best episode that ran. A crash told after that is still recorded. TuRBO studies only."""

    @field_validator("noise_max")
    @classmethod
    def _noise_bounds_ordered(cls, value: float, info: ValidationInfo) -> float:
        low = info.data.get("noise_min")
        if low is not None and not low < value:
            raise ValueError(f"must be above noise_min ({low:g})")
        return value


class TurboSettings(TurboOptions):
    """Everything a TuRBO step reads: the options and the plateau of the study's rewards."""

    plateau_reward: float | None = None
    """Rewards at or below this are the plateau (a study's failure reward: a failed or crashed
    episode); None: there is none."""

    def crash_budget_spent(self, crashes: int) -> bool:
        """Whether ``crashes`` told crashes spend the study's crash budget (``max_crashes``)."""
        return self.max_crashes is not None and crashes >= self.max_crashes

    def failure_tol(self, dim: int) -> int:
        return self.failure_tolerance or math.ceil(max(4.0, float(dim)))

    def candidates(self, dim: int) -> int:
        return self.n_candidates or min(5000, max(2000, 200 * dim))


@dataclass
class TurboState:
    """The trust region's state after the observations so far."""

    dim: int
    length: float
    success_counter: int = 0
    failure_counter: int = 0
    best_value: float = -math.inf
    collapsed: bool = False
    restarts: int = 0
    observed: int = 0
    """Observations so far (the initial point and the design move no counter)."""
    flat: bool = True
    """Every reward so far has been on the plateau (see ``TurboSettings.plateau_reward``)."""
    history: list[float] = field(default_factory=list)
    """L after each observation (for plots)."""

    def to_json(self) -> dict:
        """Strict JSON (no infinities): best_value is null before the first observation."""
        data = asdict(self)
        if not math.isfinite(data["best_value"]):
            data["best_value"] = None
        return data

    @classmethod
    def from_json(cls, data: dict) -> TurboState:
        """The state :meth:`to_json` wrote."""
        best = data.get("best_value")
        return cls(**{**data, "best_value": -math.inf if best is None else best, "history": list(data["history"])})


def initial_state(dim: int, settings: TurboSettings) -> TurboState:
    return TurboState(dim=dim, length=settings.length_init)


def update_state(state: TurboState, settings: TurboSettings, value: float) -> TurboState:
    """The state after one more observed reward (maximisation)."""
    s = replace(state, history=list(state.history))
    _advance(s, settings, value)
    return s


def _advance(s: TurboState, settings: TurboSettings, value: float) -> None:
    """Advance ``s`` in place by one observed reward (see :func:`update_state`)."""
    was_flat = s.flat
    s.flat = s.flat and settings.plateau_reward is not None and value <= settings.plateau_reward
    s.observed += 1
    if settings.widen_when_flat and s.flat:
        s.length = settings.length_max
    elif settings.widen_when_flat and was_flat:  # the first reward off the plateau: a region around it
        s.length, s.success_counter, s.failure_counter = settings.length_init, 0, 0
    elif s.observed > 1 + settings.n_init:  # the initial point and the design only set the best
        if value > s.best_value + 1e-3 * abs(s.best_value):
            s.success_counter += 1
            s.failure_counter = 0
        else:
            s.success_counter = 0
            s.failure_counter += 1
        if s.success_counter >= settings.success_tolerance:
            s.length = min(2.0 * s.length, settings.length_max)
            s.success_counter = 0
        elif s.failure_counter >= settings.failure_tol(s.dim):
            s.length /= 2.0
            s.failure_counter = 0
    s.best_value = max(s.best_value, value)
    if s.length < settings.length_min:
        if settings.restart_on_collapse:
            s.length, s.restarts = settings.length_init, s.restarts + 1
        else:
            s.length, s.collapsed = settings.length_min, True
    s.history.append(s.length)


def replay(values: list[float], dim: int, settings: TurboSettings) -> TurboState:
    """The state after ``values`` in the order they were observed (linear in their number: one
    state advanced in place, not a copy per value)."""
    state = initial_state(dim, settings)
    for v in values:
        _advance(state, settings, v)
    return state


MAX_GP_POINTS = 256
"""Most observations a step's GP is fitted on: beyond, those nearest the region's centre (a
local GP on the trust region's neighbourhood; a fit on 1,000 points costs seconds, and TuRBO's
region has shrunk well inside them by then). Studies below it are modelled on every point."""
MAX_CHOLESKY = 10_000
"""GPyTorch's linear algebra is exact (Cholesky) up to this many observations; its default (800)
turns to conjugate gradients and Lanczos above, seconds per likelihood evaluation at 1,000."""


def _exact_linear_algebra() -> None:
    """Raise GPyTorch's Cholesky threshold to MAX_CHOLESKY, once and process-wide (its settings
    are class attributes, not per thread: a context manager in one thread would end another's)."""
    import gpytorch
    import linear_operator

    for setting in {gpytorch.settings.max_cholesky_size, linear_operator.settings.max_cholesky_size}:
        if setting.value() < MAX_CHOLESKY:
            setting._set_value(MAX_CHOLESKY)


def _nearest(x, centre, k: int):
    """Mask of the ``k`` rows of ``x`` nearest ``centre`` (all rows if there are no more; ties
    by order)."""
    import torch

    mask = torch.ones(len(x), dtype=torch.bool)
    if len(x) > k:
        order = torch.argsort(((x - centre) ** 2).sum(-1), stable=True)
        mask[:] = False
        mask[order[:k]] = True
    return mask


LENGTHSCALE_BOUNDS = (0.005, 4.0)
"""The ARD lengthscales' interval in the unit cube."""
FIT_MAXITER = 200
"""Most L-BFGS-B iterations of a hyperparameter fit (they converge in 25–75 at d = 11)."""
_SQRT5 = math.sqrt(5.0)


def _sigmoid(v: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * v))


def _neg_mll(raw: np.ndarray, x: np.ndarray, y: np.ndarray, noise_min: float, noise_max: float):
    """GPyTorch's ExactMarginalLogLikelihood of the GP :func:`_fit_gp` builds, negated and per
    observation, and its gradient, in GPyTorch's raw parameters ``raw`` = (raw lengthscales (d),
    raw outputscale, raw noise, mean constant): Matérn-5/2 ARD kernel, softplus outputscale,
    lengthscales and noise through GPyTorch's Interval (sigmoid) transform. The gradient is
    analytic, ½ tr((K⁻¹ − ααᵀ) ∂K), one Cholesky and one inverse per evaluation, no autograd
    graph and no lazy tensors: BoTorch's fit_gpytorch_mll reaches the same optimum in 3–7 times
    the time (256 and 100 points, d = 11)."""
    from scipy.linalg import lapack

    n, d = x.shape
    lo, hi = LENGTHSCALE_BOUNDS
    s_ls = _sigmoid(raw[:d])
    ls = lo + (hi - lo) * s_ls
    scale = float(np.logaddexp(0.0, raw[d]))
    s_noise = float(_sigmoid(raw[d + 1]))
    noise = noise_min + (noise_max - noise_min) * s_noise
    z = x / ls
    z2 = np.einsum("ij,ij->i", z, z)
    a = z @ z.T  # → √5 r, in place
    a *= -2.0
    a += z2[:, None]
    a += z2[None, :]
    np.maximum(a, 0.0, out=a)
    np.sqrt(a, out=a)
    a *= _SQRT5
    e = np.exp(-a)
    g = a * a
    g *= 1.0 / 3.0
    g += a
    g += 1.0
    g *= e  # Matérn-5/2: (1 + √5 r + 5 r²/3) e^{−√5 r}
    cov = scale * g
    cov.flat[:: n + 1] += noise
    chol, info = lapack.dpotrf(cov, lower=1, clean=1, overwrite_a=1)
    if info:  # not positive definite at these hyperparameters: the line search backs off
        return math.inf, np.zeros_like(raw)
    res = y - raw[d + 2]
    alpha, _ = lapack.dpotrs(chol, res, lower=1)
    logdet_half = float(np.log(np.diagonal(chol)).sum())
    loss = (0.5 * float(res @ alpha) + logdet_half + 0.5 * n * math.log(2 * math.pi)) / n
    inv, _ = lapack.dpotri(chol, lower=1, overwrite_c=1)  # K⁻¹'s lower triangle; the upper is zero
    diag = inv.diagonal().copy()
    w = inv + inv.T
    w.flat[:: n + 1] = diag
    w -= np.outer(alpha, alpha)  # K⁻¹ − ααᵀ = 2 n ∂loss/∂K
    grad = np.empty_like(raw)
    grad[d + 2] = -float(alpha.sum()) / n
    grad[d + 1] = 0.5 * float(diag.sum() - alpha @ alpha) / n * (noise_max - noise_min) * s_noise * (1.0 - s_noise)
    grad[d] = 0.5 * float(np.einsum("ij,ij->", w, g)) / n * float(_sigmoid(raw[d]))
    a += 1.0
    a *= e
    a *= w
    m = a  # w ∘ ∂K/∂(r²) / (−5 scale / 6): (1 + √5 r) e^{−√5 r} w
    # Σ_ab m_ab (z_ai − z_bi)², per dimension i (m is symmetric)
    spread = 2.0 * ((z * z).T @ m.sum(1) - np.einsum("ij,ij->j", m @ z, z))
    spread *= scale * (-5.0 / 6.0)
    grad[:d] = -spread / ls / n * (hi - lo) * s_ls * (1.0 - s_ls)
    return loss, grad


def _fit_hyperparameters(x: np.ndarray, y: np.ndarray, raw0: np.ndarray, settings: TurboSettings) -> np.ndarray:
    """The raw hyperparameters that minimise :func:`_neg_mll` from ``raw0`` (L-BFGS-B, as
    BoTorch's fit); ``raw0`` itself where the fit fails."""
    from scipy.optimize import minimize

    args = (x, y, settings.noise_min, settings.noise_max)
    with np.errstate(all="ignore"):
        result = minimize(_neg_mll, raw0, args=args, jac=True, method="L-BFGS-B", options={"maxiter": FIT_MAXITER})
    return result.x if np.all(np.isfinite(result.x)) and math.isfinite(result.fun) else raw0


def _fit_gp(x, y, settings: TurboSettings):
    """A SingleTaskGP on (x, y) (Matérn-5/2 ARD, standardised y, bounded noise) with its
    hyperparameters at the marginal likelihood's optimum, in eval mode."""
    import torch
    from botorch.models import SingleTaskGP
    from botorch.models.transforms.outcome import Standardize
    from gpytorch.constraints import Interval
    from gpytorch.kernels import MaternKernel, ScaleKernel
    from gpytorch.likelihoods import GaussianLikelihood

    dim = x.shape[1]
    likelihood = GaussianLikelihood(noise_constraint=Interval(settings.noise_min, settings.noise_max))
    kernel = ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=dim, lengthscale_constraint=Interval(*LENGTHSCALE_BOUNDS)))
    model = SingleTaskGP(x, y, covar_module=kernel, likelihood=likelihood, outcome_transform=Standardize(m=1))
    parts = (
        model.covar_module.base_kernel.raw_lengthscale,
        model.covar_module.raw_outputscale,
        model.likelihood.noise_covar.raw_noise,
        model.mean_module.raw_constant,
    )
    raw0 = np.concatenate([p.detach().numpy().reshape(-1) for p in parts])
    raw = _fit_hyperparameters(x.numpy(), model.train_targets.numpy(), raw0, settings)
    with torch.no_grad():
        start = 0
        for p in parts:
            p.copy_(torch.as_tensor(raw[start : start + p.numel()]).reshape(p.shape))
            start += p.numel()
    model.eval()
    return model


def turbo_suggest(
    x: np.ndarray,
    y: np.ndarray,
    pending: np.ndarray,
    state: TurboState,
    settings: TurboSettings,
    seed: int,
    failed: np.ndarray | None = None,
    design_seed: int = 0,
) -> np.ndarray:
    """The next point in [0, 1]^d, shape (d,): :func:`turbo_suggest_batch` with q = 1."""
    return turbo_suggest_batch(x, y, pending, state, settings, seed, 1, failed, design_seed)[0]


def turbo_suggest_batch(
    x: np.ndarray,
    y: np.ndarray,
    pending: np.ndarray,
    state: TurboState,
    settings: TurboSettings,
    seed: int,
    q: int,
    failed: np.ndarray | None = None,
    design_seed: int = 0,
    source: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """The next ``q`` distinct points in [0, 1]^d, shape (q, d), from one GP fit.

    x: (n, d) observed points (the first is the initial point), y: (n,) rewards (maximised),
    pending: (m, d) points suggested and not yet told, which enter as the GP's posterior mean
    (kriging believer) so that concurrent robots get distinct suggestions. failed: (n,) which
    observations were crashes (``settings.crashes``). The first ``settings.n_init`` suggestions
    after the initial point are the Sobol design in the region around it (sequence seeded by
    ``design_seed``, the same for all its points; the whole box while on a plateau); with
    fewer than two observations there is no GP yet either: Sobol points in the region around
    the best (or only) point. Past the design, batch Thompson sampling: q posterior samples,
    each joint over the same candidates in the trust region, each picking its best candidate
    not picked before it. ``seed`` drives the step's candidates and samples through a
    ``torch.Generator`` of its own (never the global RNG, so concurrent calls stay
    reproducible); the batch for q is the first q points of the batch for any larger q.

    source: (xs (m, d), ys (m,)) told trials of related studies (a simulation, a sibling robot)
    in this study's cube and reward units, a head start (:func:`_source_mean`, a GP on them),
    as ``settings.head_start`` says: ``kernel``, the study's GP has that GP's hyperparameters
    (:func:`_gp_with_kernel_of`); ``residual``, that GP's mean is the prior mean of this study's
    reward, whose own GP models what differs, and the region is centred on the study's point of
    best posterior mean. Either way the Sobol design is skipped, and the source never enters the
    study's best or its state.
    """
    import torch
    from torch.quasirandom import SobolEngine

    _exact_linear_algebra()
    dim = state.dim
    gen = torch.Generator().manual_seed(seed)
    xt = torch.as_tensor(np.asarray(x, dtype=float).reshape(-1, dim), dtype=torch.float64)
    yt = torch.as_tensor(np.asarray(y, dtype=float).reshape(-1, 1), dtype=torch.float64)
    pt = torch.as_tensor(np.asarray(pending, dtype=float).reshape(-1, dim), dtype=torch.float64)
    crashed = torch.zeros(len(xt), dtype=torch.bool)
    if failed is not None:
        crashed = torch.as_tensor(np.asarray(failed, dtype=bool).reshape(-1))
    design_index = len(xt) + len(pt) - 1
    # a reward off the plateau that the initial point was on ends the design: the GP goes there
    left_plateau = (
        settings.widen_when_flat
        and settings.plateau_reward is not None
        and len(yt) > 0
        and float(yt[0, 0]) <= settings.plateau_reward
        and not state.flat
    )
    # a spent crash budget: the constraint decides from now on, and the design ends
    spent = settings.crash_budget_spent(int(crashed.sum()))
    constrained = settings.crashes == "constraint" or spent
    prior = _source_mean(source, dim, settings)
    # a kernel-only head start: the source's GP shapes the study's, its mean plays no part
    kernel_only = prior is not None and settings.head_start == "kernel"
    designing = len(xt) > 0 and not left_plateau and not spent and prior is None  # a source skips the design
    n_design = min(q, max(0, settings.n_init - design_index)) if designing else 0
    design = torch.zeros((0, dim), dtype=torch.float64)
    if n_design:
        engine = SobolEngine(dim, scramble=True, seed=design_seed)
        if design_index:
            engine.fast_forward(design_index)
        lb = torch.clamp(xt[0] - state.length / 2, 0.0, 1.0)
        ub = torch.clamp(xt[0] + state.length / 2, 0.0, 1.0)
        design = lb + (ub - lb) * engine.draw(n_design, dtype=torch.float64)
        if n_design == q:
            return design.numpy()
        pt = torch.cat([pt, design])  # the rest of the batch treats them as pending, as later asks would
    rest = q - n_design
    # crashes as a constraint: the reward GP sees only the episodes that ran (if two did)
    modelled = ~crashed if constrained and int((~crashed).sum()) >= 2 else torch.ones_like(crashed)
    centre = torch.full((dim,), 0.5, dtype=torch.float64)
    if len(xt):
        centre = xt[modelled][int(torch.argmax(yt[modelled]))]
    weights = torch.ones(dim, dtype=torch.float64)
    model = constraint = None
    stacked = prior is not None and not kernel_only
    residual = yt - _posterior_mean(prior, xt).reshape(-1, 1) if stacked and len(xt) else yt
    if len(xt) >= 2 or (kernel_only and len(xt)):  # with the source's kernel, one point is a GP
        # a local GP: past MAX_GP_POINTS observations, the ones nearest the centre
        local = _nearest(xt, centre, MAX_GP_POINTS)
        modelled = modelled & local
        if kernel_only:
            model = _gp_with_kernel_of(prior, xt[modelled], residual[modelled])
        else:
            model = _fit_gp(xt[modelled], residual[modelled], settings)
        if settings.centre == "mean" and not stacked:
            with torch.no_grad():
                mean = model.posterior(xt[modelled]).mean.reshape(-1)
            centre = xt[modelled][int(torch.argmax(mean))]
        weights = _region_shape(model)
        if len(pt):
            with torch.no_grad():
                believed = model.posterior(pt).mean
            model = model.condition_on_observations(pt, believed)
        if constrained and bool(crashed.any()) and len(xt) >= 2:
            # c(x) ≤ 0 is feasible: +1 where it crashed, −1 where it ran
            constraint = _fit_gp(xt[local], (2.0 * crashed[local].double() - 1.0).reshape(-1, 1), settings)
    if stacked:
        centre, weights = _source_centre(prior, model, xt[modelled], residual[modelled], weights)
    lb = torch.clamp(centre - weights * state.length / 2, 0.0, 1.0)
    ub = torch.clamp(centre + weights * state.length / 2, 0.0, 1.0)
    n_cand = max(settings.candidates(dim), rest)
    sobol = SobolEngine(dim, scramble=True, seed=seed)
    pert = lb + (ub - lb) * sobol.draw(n_cand, dtype=torch.float64)
    mask = torch.rand(n_cand, dim, dtype=torch.float64, generator=gen) <= min(1.0, 20.0 / dim)
    # perturb at least one coordinate
    mask[torch.arange(n_cand), torch.randint(0, dim, (n_cand,), generator=gen)] = True
    cand = torch.where(mask, pert, centre.expand(n_cand, dim))
    offset = _posterior_mean(prior, cand) if stacked else None
    if model is None:
        if offset is not None:  # one observation and a source: the source's best candidates
            return torch.cat([design, cand[torch.argsort(offset, descending=True)[:rest]]]).numpy()
        return torch.cat([design, cand[:rest]]).numpy()
    picks = _thompson(model, constraint, cand, rest, gen, offset)
    return torch.cat([design, cand[picks]]).numpy()


MIN_SOURCE_TRIALS = 2
"""Told source trials below which a source gives no head start (a GP needs two)."""


def _posterior_mean(model, z):
    """(N,) posterior mean of ``model`` at (N, d) points, in reward units."""
    import torch

    with torch.no_grad():
        return torch.cat([model.posterior(c).mean.reshape(-1) for c in z.split(CANDIDATE_CHUNK)])


def _source_mean(source: tuple[np.ndarray, np.ndarray] | None, dim: int, settings: TurboSettings):
    """The GP of the source trials, whose posterior mean is the study's prior mean (a residual
    stack as in Google Vizier's transfer learning: the study's own GP then models y − μ_source),
    or None without MIN_SOURCE_TRIALS of them; its points are the region's other candidate
    centres (``train_inputs``). A local GP past MAX_GP_POINTS source trials, as for the study's."""
    import torch

    if source is None or len(source[0]) < MIN_SOURCE_TRIALS:
        return None
    x, y = np.asarray(source[0], dtype=float).reshape(-1, dim), np.asarray(source[1], dtype=float).reshape(-1)
    # a study's source trials never change: its GP is fitted once, not at every suggestion
    key = hashlib.sha256(x.tobytes() + y.tobytes() + settings.model_dump_json().encode()).hexdigest()
    with _SOURCE_GPS_LOCK:
        if key in _SOURCE_GPS:
            _SOURCE_GPS.move_to_end(key)
            return _SOURCE_GPS[key]
        xs, ys = torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(y.reshape(-1, 1), dtype=torch.float64)
        keep = _nearest(xs, xs[int(torch.argmax(ys))], MAX_GP_POINTS)
        model = _fit_gp(xs[keep], ys[keep], settings)
        _posterior_mean(model, xs[:1])  # builds the prediction caches here, not in concurrent readers
        _SOURCE_GPS[key] = model
        if len(_SOURCE_GPS) > SOURCE_GP_CACHE:
            _SOURCE_GPS.popitem(last=False)
        return model


SOURCE_GP_CACHE = 32
"""Source GPs kept fitted (the most recently used): at most MAX_GP_POINTS trials and their
prediction caches, under 1 MB each."""
_SOURCE_GPS: OrderedDict = OrderedDict()
_SOURCE_GPS_LOCK = threading.Lock()


def _gp_with_kernel_of(source, x, y):
    """A GP on the study's (x (n, d), y (n, 1)) with the ``source`` GP's hyperparameters (kernel,
    noise, and its reward standardisation), fixed; its constant mean is the mean of the study's own
    rewards in those units. Eval mode, no fit: n = 1 is a GP too."""
    import copy

    import torch
    from botorch.models import SingleTaskGP

    scale = source.outcome_transform
    z = (y - scale.means.reshape(1, 1)) / scale.stdvs.reshape(1, 1)
    model = SingleTaskGP(
        x,
        z,
        covar_module=copy.deepcopy(source.covar_module),
        likelihood=copy.deepcopy(source.likelihood),
        outcome_transform=None,
    )
    with torch.no_grad():
        model.mean_module.raw_constant.fill_(float(z.mean()))
    model.eval()
    return model


def _source_centre(prior, model, x, residual, weights):
    """With a source: the region's centre, the study's point (x, residual y) with the best
    posterior mean μ_source + μ_residual (the source's best point while the study has none); and
    the region's shape, from the residual GP's lengthscales, else the source's. The source's
    points are not candidate centres: on the cartpole, where the best θ moves with the plant,
    centring on them was further behind cold TuRBO (docs/tuning.md)."""
    import torch

    (xs,) = prior.train_inputs
    points = x if len(x) else xs
    mean = _posterior_mean(prior, points)
    if model is not None:
        mean = mean + _posterior_mean(model, points)
    elif len(residual):
        mean = mean + residual.mean()
    if model is None:
        weights = _region_shape(prior)
    return points[int(torch.argmax(mean))], weights


def _region_shape(model):
    """(d,) side lengths of the trust region per unit of its length, from the GP's lengthscales:
    proportional to them, geometric mean 1 (TuRBO's)."""
    import torch

    ls = model.covar_module.base_kernel.lengthscale.detach().reshape(-1)
    weights = ls / ls.mean()
    return weights / torch.prod(weights.pow(1.0 / len(ls)))


PATH_FEATURES = 1024
"""Random Fourier features of a posterior sample path's prior part (BoTorch's default)."""
CANDIDATE_CHUNK = 1000
"""Candidates a sample path is evaluated on at once: bounds the cross-covariance block
(chunk × observations) a step holds in memory, whatever the number of candidates."""
_FEATURE_RNG = threading.Lock()
"""BoTorch draws a kernel's random features from the global torch RNG: seeded per path under
this lock (and restored after), so concurrent suggestions stay reproducible."""


def _sample_paths(model, feature_seed: int, seeds: list[int]):
    """One posterior sample path of ``model``'s latent function per seed (pathwise, Matheron's
    rule: a random-feature prior path plus the exact update by the observations; BoTorch's
    ``draw_matheron_paths``), callable on (N, d) points, giving (len(seeds), N) on the outcome
    scale. Path j depends on ``feature_seed`` (the random features, shared) and seeds[j]
    alone, so the first paths of a larger batch are those of a smaller one."""
    import torch
    from botorch.sampling.pathwise import draw_kernel_feature_paths, draw_matheron_paths, gaussian_update
    from botorch.sampling.pathwise.features import gen_kernel_features
    from linear_operator.operators import ZeroLinearOperator
    from linear_operator.utils.cholesky import psd_safe_cholesky

    gens = [torch.Generator().manual_seed(s) for s in seeds]

    def features(**kwargs):
        with _FEATURE_RNG, torch.random.fork_rng(devices=[]):
            torch.manual_seed(feature_seed)
            return gen_kernel_features(**kwargs)

    def weights(shape: torch.Size) -> torch.Tensor:  # (q, features): each path's from its own generator
        return torch.stack([torch.randn(shape[-1], generator=g, dtype=torch.float64) for g in gens])

    def update(model, sample_values, target_values):
        (points,) = model.train_inputs
        noise = model.likelihood.noise_covar(shape=points.shape[:-1])
        eps = torch.stack([torch.randn(len(points), generator=g, dtype=torch.float64) for g in gens])
        eps = eps * noise.diagonal().clamp(min=0).sqrt()
        scale_tril = psd_safe_cholesky((model.covar_module(points) + noise).to_dense())
        return gaussian_update(
            model,
            sample_values=sample_values + eps,
            target_values=target_values,
            noise_covariance=ZeroLinearOperator(len(points), len(points), dtype=points.dtype),
            scale_tril=scale_tril,
        )

    def prior(model, sample_shape):
        return draw_kernel_feature_paths(
            model,
            sample_shape=sample_shape,
            num_features=PATH_FEATURES,
            map_generator=features,
            weight_generator=weights,
        )

    with torch.no_grad():
        paths = draw_matheron_paths(model, torch.Size([len(seeds)]), prior_sampler=prior, update_strategy=update)

    def evaluate(x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return torch.cat([paths(chunk).reshape(len(seeds), -1) for chunk in x.split(CANDIDATE_CHUNK)], dim=1)

    return evaluate


def _thompson(model, constraint, cand, q: int, gen, offset=None) -> list[int]:
    """Indices of ``q`` distinct candidates: sample j picks its best candidate that no earlier
    sample picked (BoTorch's MaxPosteriorSampling without replacement). With a ``constraint``
    GP (c ≤ 0 feasible), SCBO's rule: the best feasible candidate of the sample, else the one of
    least violation (BoTorch's ConstrainedMaxPosteriorSampling). ``offset`` (N,): a prior mean
    added to every sample (a source's, when ``model`` is the residual's GP)."""
    import torch

    n = len(cand)
    # a seed per sample path (reward, then constraint), so the first samples of a larger batch
    # are those of a smaller one
    seeds = torch.randint(0, 2**62, (q + 1, 2), generator=gen).tolist()
    f = _sample_paths(model, seeds[0][0], [s[0] for s in seeds[1:]])(cand)
    if offset is not None:
        f = f + offset
    c = None if constraint is None else _sample_paths(constraint, seeds[0][1], [s[1] for s in seeds[1:]])(cand)
    taken = torch.zeros(n, dtype=torch.bool)
    picks: list[int] = []
    for j in range(q):
        score = f[j]
        if c is not None:
            feasible = c[j] <= 0
            score = torch.where(feasible, f[j], -math.inf) if bool((feasible & ~taken).any()) else -c[j]
        i = int(torch.argmax(score.masked_fill(taken, -math.inf)))
        taken[i] = True
        picks.append(i)
    return picks


def sobol_batch(index: int, q: int, dim: int, seed: int) -> np.ndarray:
    """Points ``index`` … ``index + q − 1`` of a scrambled Sobol sequence in [0, 1]^d, shape (q, d)."""
    from torch.quasirandom import SobolEngine

    if q == 0:  # torch draws no empty batch
        return np.zeros((0, dim))
    engine = SobolEngine(dim, scramble=True, seed=seed)
    if index:
        engine.fast_forward(index)
    return engine.draw(q).double().numpy()


def sobol_suggest(index: int, dim: int, seed: int) -> np.ndarray:
    """The ``index``-th point of a scrambled Sobol sequence in [0, 1]^d (the paper's baseline)."""
    return sobol_batch(index, 1, dim, seed)[0]
