"""The parameter-adaptive AMPC π(s, θ) = Ũ(s) + G̃(s)(θ − θ_nom), evaluated with numpy alone.

A model is described by one JSON-able dict (see :func:`describe`): the system's names and θ_nom,
the input features, the normalisation, and both MLPs' layers (weights as nested lists). The
same description feeds the numpy evaluator here, the C exporter and the robot client.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT_VERSION = 1


def model_file(path: str | Path) -> Path:
    """The model.json of a model directory, or ``path`` itself when it names the file."""
    path = Path(path)
    return path / "model.json" if path.is_dir() else path


def state_features(states: np.ndarray, angle_states: list[int]) -> np.ndarray:
    """Network inputs from states (..., nx): every angle φ becomes (sin φ, cos φ), so that the
    networks see the circle, on which the OCP's periodic cost makes u* continuous."""
    states = np.asarray(states, dtype=float)
    cols = []
    for i in range(states.shape[-1]):
        if i in angle_states:
            cols += [np.sin(states[..., i]), np.cos(states[..., i])]
        else:
            cols.append(states[..., i])
    return np.stack(cols, axis=-1)


_ACTIVATIONS = {
    "tanh": np.tanh,
    "relu": lambda z: np.maximum(z, 0.0),
    "gelu": lambda z: 0.5 * z * (1.0 + np.tanh(0.7978845608028654 * (z + 0.044715 * z**3))),
}
ACTIVATIONS = ("tanh", "relu", "gelu", "relu-tanh")
"""Names a network's ``activation`` may take; ``relu-tanh`` is the paper's mix (see
:func:`layer_activations`)."""


def layer_activations(activation: str, n_hidden: int) -> list[str]:
    """The activation after each of ``n_hidden`` hidden layers. ``relu-tanh``: ReLU in the first
    half, tanh in the second (the larger half when odd). The paper says only "a mixture of tanh and
    ReLU"; ReLU layers first cut the input space into pieces cheaply, the tanh layers last keep the
    output smooth where u* and its sensitivities are smooth."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; one of {', '.join(ACTIVATIONS)}")
    if activation != "relu-tanh":
        return [activation] * n_hidden
    n_relu = n_hidden // 2
    return ["relu"] * n_relu + ["tanh"] * (n_hidden - n_relu)


@dataclass
class Mlp:
    """Dense layers; ``activation`` after every layer but the last; optionally plus a linear
    map of the input (``skip``), so that the layers learn what is not linear."""

    weights: list[np.ndarray]
    """Per layer (out, in)."""
    biases: list[np.ndarray]
    activation: str
    skip: np.ndarray | None = None
    """(out, in) weight of the linear skip connection; None: none."""

    @classmethod
    def from_description(cls, d: dict) -> Mlp:
        return cls(
            [np.asarray(w, dtype=float) for w in d["weights"]],
            [np.asarray(b, dtype=float) for b in d["biases"]],
            d["activation"],
            None if d.get("skip") is None else np.asarray(d["skip"], dtype=float),
        )

    def __call__(self, z: np.ndarray) -> np.ndarray:
        acts = layer_activations(self.activation, len(self.weights) - 1)
        y = z
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            y = y @ w.T + b
            if k < len(acts):
                y = _ACTIVATIONS[acts[k]](y)
        return y if self.skip is None else y + z @ self.skip.T


class AmpcPolicy:
    """π(s, θ) from a model description; numpy only, allocation-light for one state.

    u = clip(Ũ(s) + G̃(s) (θ − θ_nom), u_min, u_max); Ũ: (nu,), G̃: (nu, n_theta).
    """

    def __init__(self, description: dict) -> None:
        if description.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"unsupported model format {description.get('format_version')!r}")
        d = description
        self.description = d
        self.parameter_names: list[str] = list(d["parameter_names"])
        self.theta_nominal = np.asarray(d["theta_nominal"], dtype=float)
        self.angle_states = list(d["angle_states"])
        norm = d["normalisation"]
        self.in_mean = np.asarray(norm["input_mean"], dtype=float)
        self.in_scale = np.asarray(norm["input_scale"], dtype=float)
        self.u_mean = np.asarray(norm["u_mean"], dtype=float)
        self.u_scale = np.asarray(norm["u_scale"], dtype=float)
        self.g_mean = np.asarray(norm["g_mean"], dtype=float)
        self.g_scale = np.asarray(norm["g_scale"], dtype=float)
        self.nu = len(d["input_names"])
        self.n_theta = len(self.parameter_names)
        self.u_min = np.asarray(d["u_min"], dtype=float)
        self.u_max = np.asarray(d["u_max"], dtype=float)
        self.action_net = Mlp.from_description(d["action_net"])
        self.sensitivity_net = Mlp.from_description(d["sensitivity_net"])

    def _z(self, states: np.ndarray) -> np.ndarray:
        return (state_features(states, self.angle_states) - self.in_mean) / self.in_scale

    def nominal_action(self, states: np.ndarray) -> np.ndarray:
        """Ũ(s): (..., nu)."""
        return self.action_net(self._z(states)) * self.u_scale + self.u_mean

    def sensitivity(self, states: np.ndarray) -> np.ndarray:
        """G̃(s) ≈ ∂u*/∂θ at θ_nom: (..., nu, n_theta), input units per unit of θ."""
        g = self.sensitivity_net(self._z(states)) * self.g_scale + self.g_mean
        return g.reshape(*g.shape[:-1], self.nu, self.n_theta)

    def theta_vector(self, theta: dict[str, float] | np.ndarray | None) -> np.ndarray:
        if theta is None:
            return self.theta_nominal
        if isinstance(theta, dict):
            unknown = set(theta) - set(self.parameter_names)
            if unknown:
                raise ValueError(f"unknown parameters {sorted(unknown)}; the model has {self.parameter_names}")
            return np.array([theta.get(n, v) for n, v in zip(self.parameter_names, self.theta_nominal, strict=True)])
        return np.asarray(theta, dtype=float)

    def __call__(self, state: np.ndarray, theta: dict[str, float] | np.ndarray | None = None) -> np.ndarray:
        """u for one state (nx,) or a batch (..., nx) at parameters θ (default θ_nom)."""
        dtheta = self.theta_vector(theta) - self.theta_nominal
        u = self.nominal_action(state) + np.einsum("...ij,j->...i", self.sensitivity(state), dtheta)
        return np.clip(u, self.u_min, self.u_max)
