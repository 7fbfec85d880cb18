"""The structure around the networks, seen from training: the policy structure and control period
a training option picks, what Ũ learns inside it (the optimal input, or the residual around the
robot's own feedback) and the scale of its outputs, the features that carry no information (a
free state's), and the model card around trained networks."""

from __future__ import annotations

from typing import Any

import numpy as np

from workers.model_card import ModelCard, Network, Normalisation
from workers.policy import feedback_input
from workers.structures import AmpcStructure, LqrResidualStructure, PolicyStructure
from workers.systems import System


def system_card(
    system: System,
    control_dt: float,
    normalisation: Normalisation,
    action_net: Network,
    sensitivity_net: Network,
    **recorded: Any,
) -> ModelCard:
    """A card around the given networks with ``system``'s names, units, θ_nom, tuning bounds,
    input bounds and angle states, evaluated every ``control_dt`` s; ``recorded``: the card's
    remaining fields (settings, metrics, validation, history, provenance)."""
    return ModelCard(
        system=system.name,
        state_names=system.state_names,
        state_units=system.state_units,
        input_names=system.input_names,
        input_units=system.input_units,
        parameter_names=system.parameter_names,
        parameter_units=tuple(p.unit for p in system.parameters),
        theta_nominal=system.theta_nominal,
        theta_bound=system.theta_bound,
        u_min=system.u_min,
        u_max=system.u_max,
        control_dt=control_dt,
        angle_states=tuple(system.angle_states),
        normalisation=normalisation,
        action_net=action_net,
        sensitivity_net=sensitivity_net,
        **recorded,
    )


def policy_structure(system: System, option: str, ocp_dt: float) -> tuple[PolicyStructure, float]:
    """(structure, control period [s]) of a training's ``structure`` option (see
    :attr:`TrainingSettings.structure`) for ``system`` whose data were solved at ``ocp_dt``."""
    if option == "ampc":
        return AmpcStructure(), ocp_dt
    return system.policy_structure, system.policy_dt or ocp_dt


FREE_STATE_SCALE = 1e12
"""Normalisation scale of a free state's features: |z| < 1e-9 for any value it takes on a robot."""


def feature_columns(system: System, states: tuple[int, ...]) -> list[int]:
    """Columns of :func:`workers.policy.state_features` that hold the given states (two per angle)."""
    cols, k = [], 0
    for i in range(system.nx):
        width = 2 if i in system.angle_states else 1
        if i in states:
            cols += list(range(k, k + width))
        k += width
    return cols


def action_labels(
    structure: PolicyStructure, states: np.ndarray, u0: np.ndarray, free_states: tuple[int, ...] = ()
) -> np.ndarray:
    """What Ũ learns at states (M, nx) from the optimal first inputs u0 (M, nu): u0 itself for the
    plain AMPC, the residual u0 − u_fb(states) around an ``lqr_residual`` structure's feedback.

    The feedback's terms in the system's free states (which the networks do not see, see
    :data:`FREE_STATE_SCALE`; the wheelbot's LQR feeds back the reaction-wheel angle) are left out
    of the label: the networks cannot cancel them, so the policy keeps that part of the robot's
    feedback on top of the expert's input."""
    fb_states = np.array(states, dtype=float)
    fb_states[..., list(free_states)] = 0.0
    return u0 - feedback_input(structure, fb_states, u0.shape[-1])


def action_label_jacobian(
    structure: PolicyStructure, du0_dx0: np.ndarray, free_states: tuple[int, ...] = ()
) -> np.ndarray:
    """∂(Ũ's label)/∂x (M, nu, nx) from ∂u*_0/∂x0 (M, nu, nx): itself for the plain AMPC, plus K
    (without its free-state columns, see :func:`action_labels`) around an ``lqr_residual``."""
    if not isinstance(structure, LqrResidualStructure):
        return du0_dx0
    gain = structure.gain_matrix(du0_dx0.shape[-1])
    gain[:, list(free_states)] = 0.0
    return du0_dx0 + gain[None]


def action_scale(system: System, structure: PolicyStructure) -> np.ndarray:
    """(nu,) normalisation of Ũ's outputs: the residual's clip, or the input bounds."""
    if isinstance(structure, LqrResidualStructure):
        return np.asarray(structure.residual_limit)
    return np.maximum(np.abs(np.asarray(system.u_min)), np.abs(np.asarray(system.u_max)))
