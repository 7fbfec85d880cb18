"""The networks in torch: the MLPs both networks are (:func:`mlp`), the losses, the features
the networks see as a differentiable function of the state, a card's description of a trained
network, and π(s, θ) rebuilt from a card as the reference every other evaluator is checked against."""

from __future__ import annotations

import numpy as np

from workers.model_card import ModelCard, Network, layer_activations
from workers.structures import LqrResidualStructure
from workers.systems.defaults import NetworkSettings


def mlp(n_in: int, n_out: int, net: NetworkSettings):
    import torch

    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU, "gelu": lambda: torch.nn.GELU(approximate="tanh")}
    layers: list = []
    width = n_in
    for h, name in zip(net.hidden, layer_activations(net.activation, len(net.hidden)), strict=True):
        layers += [torch.nn.Linear(width, h), act[name]()]
        width = h
    layers.append(torch.nn.Linear(width, n_out))
    body = torch.nn.Sequential(*layers).double()
    if not net.skip:
        return body

    class SkipMlp(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = body
            self.skip = torch.nn.Linear(n_in, n_out, bias=False).double()
            torch.nn.init.zeros_(self.skip.weight)

        def forward(self, z):
            return self.body(z) + self.skip(z)

    return SkipMlp()


def loss_function(kind: str):
    def l15(pred, target):
        e = (pred - target).abs()
        return (e**1.5).mean() + 0.1 * e.mean()

    def mse(pred, target):
        return ((pred - target) ** 2).mean()

    return l15 if kind == "l1.5" else mse


def torch_features(states, angles: list[int], in_mean, in_scale):
    """The networks' normalised inputs from states (B, nx) in torch (see
    :func:`workers.policy.state_features`), differentiable in the states."""
    import torch

    cols = []
    for i in range(states.shape[1]):
        if i in angles:
            cols += [torch.sin(states[:, i]), torch.cos(states[:, i])]
        else:
            cols.append(states[:, i])
    return (torch.stack(cols, dim=1) - in_mean) / in_scale


def card_network(model, activation: str) -> Network:
    """The card's description of a torch MLP built by :func:`mlp` (weights copied out)."""
    import torch

    body = model if isinstance(model, torch.nn.Sequential) else model.body
    linear = [m for m in body if isinstance(m, torch.nn.Linear)]
    return Network(
        activation,
        tuple(m.weight.detach().numpy().copy() for m in linear),
        tuple(m.bias.detach().numpy().copy() for m in linear),
        None if body is model else model.skip.weight.detach().numpy().copy(),
    )


def torch_network(net: Network):
    """The torch MLP of :func:`mlp` with a card's network's weights copied in: the inverse of
    :func:`card_network` (what π is rebuilt from, and what a warm-started training starts from)."""
    import torch

    skip = net.skip is not None
    model = mlp(net.n_in, net.n_out, NetworkSettings(net.hidden, net.activation, skip=skip))
    body = model.body if skip else model
    linear = [m for m in body if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for m, w, b in zip(linear, net.weights, net.biases, strict=True):
            m.weight.copy_(torch.tensor(np.asarray(w), dtype=torch.float64))
            m.bias.copy_(torch.tensor(np.asarray(b), dtype=torch.float64))
        if skip:
            model.skip.weight.copy_(torch.tensor(np.asarray(net.skip), dtype=torch.float64))
    return model


def torch_policy(card: ModelCard):
    """π(s, θ) as a torch module (state (B, nx), θ (B, n_theta)) → u (B, nu), rebuilt from a
    card with its structure (see :class:`workers.policy.AmpcPolicy`): the reference the numpy,
    ONNX and C evaluators are checked against."""
    import torch

    def tensor(values) -> torch.Tensor:
        return torch.tensor(np.asarray(values), dtype=torch.float64)

    nu, nt = card.nu, card.n_theta

    structure = card.structure
    residual = isinstance(structure, LqrResidualStructure)

    class Ampc(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.action = torch_network(card.action_net)
            self.sensitivity = torch_network(card.sensitivity_net)
            self.angles = list(card.angle_states)
            self.nx = len(card.state_names)
            self.register_buffer("theta_nominal", tensor(card.theta_nominal))
            self.register_buffer("u_min", tensor(card.u_min))
            self.register_buffer("u_max", tensor(card.u_max))
            for k, v in card.normalisation.to_json().items():
                self.register_buffer(k, tensor(v))
            if residual:
                self.register_buffer("gain", tensor(structure.gain_matrix(self.nx)))
                self.register_buffer("residual_limit", tensor(structure.residual_limit))
                self.cutoff_states = list(structure.cutoff_states)
                self.cutoff_angle = structure.cutoff_angle

        def forward(self, state, theta):
            z = torch_features(state, self.angles, self.input_mean, self.input_scale)
            u = self.action(z) * self.u_scale + self.u_mean
            g = (self.sensitivity(z) * self.g_scale + self.g_mean).reshape(-1, nu, nt)
            u = u + torch.einsum("bij,bj->bi", g, theta - self.theta_nominal)
            if not residual:
                return torch.maximum(torch.minimum(u, self.u_max), self.u_min)
            r = torch.maximum(torch.minimum(u, self.residual_limit), -self.residual_limit)
            u = torch.maximum(torch.minimum(-(state @ self.gain.T) + r, self.u_max), self.u_min)
            tilt = state[:, self.cutoff_states].abs().amax(dim=1, keepdim=True)
            return torch.where(tilt > self.cutoff_angle, torch.zeros_like(u), u)

    return Ampc().double().eval()
