"""What a system sets for the generic pipeline beyond its OCP: the networks that learn its MPC,
the settings of a study that tunes it, and the sizes of its synthesis benchmark. Every
system declares all three (checked when it is registered), so no generic code falls back to
another system's choices."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class NetworkSettings:
    """One MLP of the policy."""

    hidden: tuple[int, ...]
    """Widths of the hidden layers."""
    activation: str = "tanh"
    """tanh | relu | gelu | relu-tanh (the paper's mix: ReLU, then tanh; see
    :func:`workers.policy.layer_activations`)."""
    lr: float = 3e-3
    """AdamW learning rate (cosine-decayed to 5% over the epochs)."""
    skip: bool = False
    """Add a linear map of the input to the output (zero at the start). Not in the paper: it lets
    a small dataset fix the local linear feedback that balancing needs, which the layers alone
    learn only from many samples near the equilibrium."""


@dataclass(frozen=True)
class NetworkDefaults:
    """The networks a training of the system gets where its request leaves them unset."""

    action: NetworkSettings
    """Ũ(s) ≈ u*_0(s; θ_nom)."""
    sensitivity: NetworkSettings
    """G̃(s) ≈ ∂u*_0/∂θ(s; θ_nom)."""


@dataclass(frozen=True)
class StudyDefaults:
    """A tuning study's settings for the system, used where a study request leaves them out."""

    length_init: float
    """TuRBO's initial base length L of the trust region in the unit cube."""
    failure_tolerance: int | None
    """Consecutive non-improvements that halve L; None: ceil(max(4, d))."""
    failure_reward: float
    """Reward recorded for a crashed episode."""


@dataclass(frozen=True)
class BenchmarkSizes:
    """How ``bench/synthesis.py`` measures the system's synthesis rate on two workers."""

    samples: int
    """Samples of the 1-worker phase (the 2-worker phase solves twice as many)."""
    fd_samples: int
    """Samples of the all-checked finite-difference phase."""
    shard_size: int
    """Samples per shard in every phase."""
    split_samples: int
    """Samples of the where-IPOPT's-time-goes measurement."""
    target_rate: float
    """Accepted samples per core-hour the synthesis should reach."""
    reference: str
    """What the reference rate is (printed with the ratio)."""
    reference_rate: float
    """The reference's accepted samples per core-hour."""
