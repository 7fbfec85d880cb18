"""The structures around a policy's networks, as a model card describes them: the plain AMPC, and
a robot's own feedback plus the networks' bounded residual (the Mini Wheelbot's deployed
controller). Every evaluator (numpy, torch, ONNX, C) builds the same control law from these."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from workers.errors import InvalidInputError


@dataclass(frozen=True)
class AmpcStructure:
    """The parameter-adaptive AMPC: u = clip(Ũ(s) + G̃(s) (θ − θ_nom), u_min, u_max)."""

    kind: Literal["ampc"] = "ampc"

    def check(self, nx: int, nu: int) -> None:
        """Nothing to check: the plain AMPC has no data of its own."""

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> AmpcStructure:
        return cls(**{k: v for k, v in d.items() if k != "kind"})


@dataclass(frozen=True)
class StateFeedback:
    """The linear state feedback of one input: u_fb = −Σ_k gains[k] · s[states[k]] (the firmware's
    u = −K e, with K's sign as the robot's configuration writes it)."""

    states: tuple[int, ...]
    """Indices of the states fed back, in the card's state order."""
    gains: tuple[float, ...]
    """One gain per entry of ``states``, in input units per state unit."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "states", tuple(int(i) for i in self.states))
        object.__setattr__(self, "gains", tuple(float(k) for k in np.asarray(self.gains, dtype=float).ravel()))


@dataclass(frozen=True)
class LqrResidualStructure:
    """A fixed stabilising feedback plus a bounded correction by the networks, as a robot's
    firmware evaluates it (the Mini Wheelbot's, ``shared/reference/wheelbot.md`` §5.2):

    u = clip(u_fb(s) + clip(Ũ(s) + G̃(s) (θ − θ_nom), −residual_limit, residual_limit), u_min, u_max),
    u_fb,i = −K_i s (one :class:`StateFeedback` per input), and u = 0 where |s_j| > cutoff_angle
    for any j in ``cutoff_states``.

    The outer clip is the card's ``u_min``/``u_max`` and the period the card's ``control_dt``, as
    for every structure; the networks learn the residual r* = u*_0 − u_fb(s) (K is fixed, so
    ∂r*/∂θ = ∂u*_0/∂θ)."""

    feedback: tuple[StateFeedback, ...]
    """One feedback per input, in input order."""
    residual_limit: tuple[float, ...]
    """(nu,) bound of the networks' correction |Ũ + G̃ Δθ|, input units (the wheelbot's 0.1 N·m)."""
    cutoff_states: tuple[int, ...]
    """States (angles) whose magnitude beyond ``cutoff_angle`` switches the inputs off."""
    cutoff_angle: float
    """[rad]: the firmware's α_max (0.8 rad on the wheelbot)."""
    kind: Literal["lqr_residual"] = "lqr_residual"

    def __post_init__(self) -> None:
        feedback = tuple(f if isinstance(f, StateFeedback) else StateFeedback(**f) for f in self.feedback)
        object.__setattr__(self, "feedback", feedback)
        object.__setattr__(self, "residual_limit", tuple(float(v) for v in self.residual_limit))
        object.__setattr__(self, "cutoff_states", tuple(int(i) for i in self.cutoff_states))
        object.__setattr__(self, "cutoff_angle", float(self.cutoff_angle))

    def gain_matrix(self, nx: int) -> np.ndarray:
        """K (nu, nx) with u_fb = −K s: the feedbacks written out densely."""
        k = np.zeros((len(self.feedback), nx))
        for i, fb in enumerate(self.feedback):
            k[i, list(fb.states)] = fb.gains
        return k

    def check(self, nx: int, nu: int) -> None:
        """Raise :class:`InvalidInputError` (field ``structure.…``) unless it fits nx states and nu inputs."""
        if len(self.feedback) != nu:
            raise InvalidInputError(
                "structure.feedback", f"needs one feedback per input ({nu}), has {len(self.feedback)}"
            )
        for i, fb in enumerate(self.feedback):
            if len(fb.states) != len(fb.gains) or any(not 0 <= j < nx for j in fb.states):
                raise InvalidInputError(
                    f"structure.feedback[{i}]", f"needs one gain per state index, indices in [0, {nx})"
                )
        if len(self.residual_limit) != nu or any(not v > 0 for v in self.residual_limit):
            raise InvalidInputError("structure.residual_limit", f"needs {nu} positive values")
        if any(not 0 <= j < nx for j in self.cutoff_states):
            raise InvalidInputError("structure.cutoff_states", f"must be state indices in [0, {nx})")
        if not self.cutoff_angle > 0:
            raise InvalidInputError("structure.cutoff_angle", "must be positive")

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "feedback": [{"states": list(f.states), "gains": list(f.gains)} for f in self.feedback],
            "residual_limit": list(self.residual_limit),
            "cutoff_states": list(self.cutoff_states),
            "cutoff_angle": self.cutoff_angle,
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> LqrResidualStructure:
        return cls(**{k: v for k, v in d.items() if k != "kind"})


PolicyStructure = AmpcStructure | LqrResidualStructure
"""The structures a card may describe around its networks, told apart by ``kind``."""
STRUCTURES: dict[str, type[AmpcStructure] | type[LqrResidualStructure]] = {
    "ampc": AmpcStructure,
    "lqr_residual": LqrResidualStructure,
}
"""Every :data:`PolicyStructure` by its ``kind``."""


def structure_from_json(d: Mapping[str, Any]) -> PolicyStructure:
    kind = d.get("kind")
    if kind not in STRUCTURES:
        raise InvalidInputError("structure.kind", f"unknown {kind!r}; one of {', '.join(STRUCTURES)}")
    return STRUCTURES[kind].from_json(d)
