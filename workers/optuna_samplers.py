"""Optuna's samplers as study strategies: its TPE (multivariate, with a constant liar for pending
trials) and its GP sampler, run on a study's trials in the unit cube.

The service keeps its own robot semantics (leases, idempotent tells, batches, the crash record):
each suggestion rebuilds an in-memory Optuna study from the study's told trials — a crashed
episode told as the study's failure reward, as TuRBO sees it — and its pending ones as running
trials, then asks. Seeded per (study seed, trial number), so the same seed and rewards give the
same θ sequence, as TuRBO's do.
"""

from __future__ import annotations

import logging

import numpy as np

OPTUNA_STRATEGIES = ("optuna-tpe", "optuna-gp")
"""Study strategies that run an Optuna sampler (``Strategy`` in the API)."""


def optuna_suggest(strategy: str, x: np.ndarray, y: np.ndarray, pending: np.ndarray, seed: int, k: int) -> np.ndarray:
    """The next ``k`` points in the unit cube, shape (k, d), from Optuna's sampler ``strategy``.

    x: (n, d) told points, y: (n,) their rewards (maximised); pending: (m, d) points asked but not
    yet told, which the sampler treats as running trials (TPE: as a constant liar); the k points
    are asked one after another, each running while the next is asked."""
    import optuna
    from optuna.distributions import FloatDistribution
    from optuna.trial import TrialState, create_trial

    optuna.logging.set_verbosity(logging.WARNING)
    dim = x.shape[1] if x.size else pending.shape[1]
    dists = {f"x{i}": FloatDistribution(0.0, 1.0) for i in range(dim)}
    if strategy == "optuna-tpe":
        sampler: optuna.samplers.BaseSampler = optuna.samplers.TPESampler(
            seed=seed, multivariate=True, constant_liar=True
        )
    elif strategy == "optuna-gp":
        sampler = optuna.samplers.GPSampler(seed=seed)
    else:
        raise ValueError(f"not an Optuna strategy: {strategy}")
    study = optuna.create_study(direction="maximize", sampler=sampler)

    def params(row: np.ndarray) -> dict[str, float]:
        # clipped: the cube's edges in float arithmetic must stay inside the distributions
        return {name: float(np.clip(v, 0.0, 1.0)) for name, v in zip(dists, row, strict=True)}

    study.add_trials(
        [create_trial(params=params(row), distributions=dists, value=float(v)) for row, v in zip(x, y, strict=True)]
        + [create_trial(state=TrialState.RUNNING, params=params(row), distributions=dists) for row in pending]
    )
    out = np.empty((k, dim))
    for j in range(k):
        trial = study.ask(fixed_distributions=dists)
        out[j] = [trial.params[name] for name in dists]
    return out
