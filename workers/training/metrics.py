"""How good trained networks are on held-out samples: :func:`held_out_metrics`."""

from __future__ import annotations

from typing import Any

import numpy as np

from workers.model_card import ModelCard
from workers.policy import AmpcPolicy
from workers.systems import get_system
from workers.training.structure import action_label_jacobian, action_labels


def held_out_metrics(
    card: ModelCard,
    states: np.ndarray,
    u0: np.ndarray,
    g0: np.ndarray,
    reference: tuple[float, np.ndarray] | None = None,
    dx0: np.ndarray | None = None,
) -> dict:
    """RMSE of Ũ and G̃ on held-out samples (states (M, nx), optimal first inputs u0 (M, nu),
    g0 (M, nu, n_theta)) against their labels (see :func:`action_labels`: u0, or the residual
    around the card's feedback), absolute and relative to ``reference``: the std of Ũ's training
    labels (all entries) and of G̃'s per parameter (n_theta,) (default: those of the held-out
    ones). The training split's spread is the yardstick: a hold-out of a few rows has next to none.
    With dx0 (M, nu, nx), also the RMSE of ∂Ũ/∂x (central differences of the network) against
    :func:`action_label_jacobian`, relative to that label's spread."""
    free = get_system(card.system).free_states
    labels = action_labels(card.structure, states, u0, free)
    std_u, std_g = reference if reference is not None else (float(labels.std()), g0.std(axis=(0, 1)))
    pol = AmpcPolicy(card)
    eu = pol.nominal_action(states) - labels
    eg = pol.sensitivity(states) - g0
    rmse_u = float(np.sqrt(np.mean(eu**2)))
    rmse_g = np.sqrt(np.mean(eg**2, axis=(0, 1)))
    std_g = std_g + 1e-12
    metrics: dict[str, Any] = {
        "rmse_u": rmse_u,
        "rmse_u_rel": rmse_u / (std_u + 1e-12),
        "rmse_g": dict(zip(card.parameter_names, rmse_g.tolist(), strict=True)),
        "rmse_g_rel": dict(zip(card.parameter_names, (rmse_g / std_g).tolist(), strict=True)),
    }
    if dx0 is not None and len(states):
        label = action_label_jacobian(card.structure, dx0, free)
        h = 1e-6 * np.maximum(states.std(axis=0), 1e-3)
        jac = np.empty_like(label)
        for i in range(states.shape[1]):
            step = np.zeros(states.shape[1])
            step[i] = h[i]
            jac[:, :, i] = (pol.nominal_action(states + step) - pol.nominal_action(states - step)) / (2 * h[i])
        rmse_j = float(np.sqrt(np.mean((jac - label) ** 2)))
        metrics.update({"rmse_dudx": rmse_j, "rmse_dudx_rel": rmse_j / (float(label.std()) + 1e-12)})
    return metrics
