"""The parameter-adaptive AMPC π(s, θ) = Ũ(s) + G̃(s)(θ − θ_nom), evaluated with numpy alone.

A model is described by its card (:class:`workers.model_card.ModelCard`): the system's names and
θ_nom, the input features, the normalisation, both MLPs and the structure around them (the plain
AMPC, or a fixed feedback plus the networks' bounded residual). The same card feeds the numpy
evaluator here, the torch, ONNX and C exporters and the robot client.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from workers.errors import InvalidInputError
from workers.model_card import ModelCard, Network, layer_activations
from workers.structures import LqrResidualStructure, PolicyStructure


def state_features(states: np.ndarray, angle_states: tuple[int, ...] | list[int]) -> np.ndarray:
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


def feedback_input(structure: PolicyStructure, states: np.ndarray, nu: int) -> np.ndarray:
    """u_fb(s) = −K s of an ``lqr_residual`` structure for states (..., nx) → (..., nu), input
    units, before any clip; zeros for the plain AMPC (whose networks give the whole input)."""
    states = np.asarray(states, dtype=float)
    if not isinstance(structure, LqrResidualStructure):
        return np.zeros((*states.shape[:-1], nu))
    return -(states @ structure.gain_matrix(states.shape[-1]).T)


def structured_input(structure: PolicyStructure, state: np.ndarray, correction: np.ndarray, u_min, u_max) -> np.ndarray:
    """The input a robot's controller of ``structure`` applies at ``state`` (..., nx) when its
    networks give ``correction`` (..., nu): the whole input clipped to [u_min, u_max] for the plain
    AMPC; u_fb(s) plus the correction clipped to the residual limit, then to the bounds, and 0 past
    the cut-off angle for an ``lqr_residual`` structure."""
    state = np.asarray(state, dtype=float)
    if not isinstance(structure, LqrResidualStructure):
        return np.clip(correction, u_min, u_max)
    limit = np.asarray(structure.residual_limit)
    nu = limit.size
    u = np.clip(feedback_input(structure, state, nu) + np.clip(correction, -limit, limit), u_min, u_max)
    cut = np.any(np.abs(state[..., list(structure.cutoff_states)]) > structure.cutoff_angle, axis=-1)
    return np.where(cut[..., None], 0.0, u)


def in_structure(expert: Callable[[np.ndarray], np.ndarray], structure: PolicyStructure, u_min, u_max):
    """``expert`` (state (nx,) → its whole input (nu,)) as a robot's controller of ``structure``
    would apply it were its networks exact: the correction u(s) − u_fb(s) through
    :func:`structured_input`. The best that an imitation in that structure can do."""
    nu = len(u_min)

    def policy(state: np.ndarray) -> np.ndarray:
        correction = np.asarray(expert(state), dtype=float) - feedback_input(structure, state, nu)
        return structured_input(structure, state, correction, u_min, u_max)

    return policy


_ACTIVATIONS = {
    "tanh": np.tanh,
    "relu": lambda z: np.maximum(z, 0.0),
    "gelu": lambda z: 0.5 * z * (1.0 + np.tanh(0.7978845608028654 * (z + 0.044715 * z**3))),
}


def mlp(net: Network, z: np.ndarray) -> np.ndarray:
    """The network's output for inputs z (..., n_in) → (..., n_out)."""
    acts = layer_activations(net.activation, len(net.weights) - 1)
    y = z
    for k, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        y = y @ w.T + b
        if k < len(acts):
            y = _ACTIVATIONS[acts[k]](y)
    return y if net.skip is None else y + z @ net.skip.T


class AmpcPolicy:
    """π(s, θ) of a model card; numpy only, allocation-light for one state.

    Plain AMPC: u = clip(Ũ(s) + G̃(s) (θ − θ_nom), u_min, u_max); Ũ: (nu,), G̃: (nu, n_theta).
    ``lqr_residual``: u = clip(−K s + clip(Ũ + G̃ Δθ, ±residual_limit), u_min, u_max), and 0 beyond
    the angle cut-off (see :class:`workers.model_card.LqrResidualStructure`).
    """

    def __init__(self, card: ModelCard) -> None:
        self.card = card
        self.parameter_names = card.parameter_names
        self.theta_nominal = card.theta_nominal
        self.nu = card.nu
        self.n_theta = card.n_theta

    def _z(self, states: np.ndarray) -> np.ndarray:
        norm = self.card.normalisation
        return (state_features(states, self.card.angle_states) - norm.input_mean) / norm.input_scale

    def nominal_action(self, states: np.ndarray) -> np.ndarray:
        """Ũ(s): (..., nu), input units."""
        return self._action(self._z(states))

    def sensitivity(self, states: np.ndarray) -> np.ndarray:
        """G̃(s) ≈ ∂u*/∂θ at θ_nom: (..., nu, n_theta), input units per unit of θ."""
        return self._sensitivity(self._z(states))

    def _action(self, z: np.ndarray) -> np.ndarray:
        norm = self.card.normalisation
        return mlp(self.card.action_net, z) * norm.u_scale + norm.u_mean

    def _sensitivity(self, z: np.ndarray) -> np.ndarray:
        norm = self.card.normalisation
        g = mlp(self.card.sensitivity_net, z) * norm.g_scale + norm.g_mean
        return g.reshape(*g.shape[:-1], self.nu, self.n_theta)

    def theta_vector(self, theta: Mapping[str, float] | np.ndarray | None) -> np.ndarray:
        """θ (n_theta,) from ``{name: value}`` overrides of θ_nom, an array, or None (θ_nom)."""
        if theta is None:
            return self.theta_nominal
        if isinstance(theta, Mapping):
            unknown = sorted(set(theta) - set(self.parameter_names))
            if unknown:
                raise InvalidInputError(
                    f"theta.{unknown[0]}",
                    f"unknown parameters {unknown}; the model has {', '.join(self.parameter_names)}",
                )
            return np.array([theta.get(n, v) for n, v in zip(self.parameter_names, self.theta_nominal, strict=True)])
        vector = np.asarray(theta, dtype=float)
        if vector.shape != (self.n_theta,):
            raise InvalidInputError("theta", f"needs {self.n_theta} values, has shape {vector.shape}")
        return vector

    def __call__(self, state: np.ndarray, theta: Mapping[str, float] | np.ndarray | None = None) -> np.ndarray:
        """u for one state (nx,) or a batch (..., nx) at parameters θ (default θ_nom)."""
        state = np.asarray(state, dtype=float)
        dtheta = self.theta_vector(theta) - self.theta_nominal
        z = self._z(state)  # both networks see the same features
        u = self._action(z) + np.einsum("...ij,j->...i", self._sensitivity(z), dtheta)
        return structured_input(self.card.structure, state, u, self.card.u_min, self.card.u_max)
