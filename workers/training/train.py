"""Training the two networks of the parameter-adaptive AMPC, :func:`train`, in named steps: split,
label (in the system's structure), normalise in one pass, fit Ũ, fit G̃, describe them in a card.

Action network Ũ: state features → the first input u*_0 (nu). The first input is what the
robot applies at every control step; the N-step trajectory would spend the network's capacity
on inputs that are never applied. Sensitivity network G̃: state features → ∂u*_0/∂θ
(nu × n_theta), trained on normalised targets (mean, 3·std per entry, clipped to ±clip).

In an ``lqr_residual`` structure (a system's :attr:`System.policy_structure`) Ũ learns the
residual r* = u*_0 − u_fb(x0) instead, computed here from the stored u*_0 (u_fb = −K x0, K fixed,
so G̃'s label ∂r*/∂θ = ∂u*_0/∂θ is unchanged), and the card runs at the system's period.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from workers.errors import InvalidInputError
from workers.model_card import ModelCard, Network, Normalisation, Provenance
from workers.policy import state_features
from workers.structures import PolicyStructure
from workers.systems import System, get_system
from workers.training.fit import StateSlopes, fit_network
from workers.training.metrics import held_out_metrics
from workers.training.networks import card_network, torch_network
from workers.training.samples import STATS_CHUNK_ROWS, MirroredSamples, Moments, TrainingData
from workers.training.settings import TrainingSettings
from workers.training.structure import (
    FREE_STATE_SCALE,
    action_label_jacobian,
    action_labels,
    action_scale,
    feature_columns,
    policy_structure,
    system_card,
)


@dataclass
class TrainedModel:
    """Result of a training run: the model card (networks, metrics, history; no validation yet)
    and the torch state dicts of both networks."""

    card: ModelCard
    torch_state: dict


class LabelledRows:
    """The virtual training rows as the networks see them, and their normalisation.

    ``rows(idx)`` gives (states (m, nx), features, Ũ's labels (m, nu), G̃'s labels (m, nu·n_theta))
    at the (mirrored) states themselves: u_fb depends on the redrawn free states."""

    def __init__(self, system: System, structure: PolicyStructure, samples: MirroredSamples, nu: int, nt: int) -> None:
        self.system, self.structure, self.samples, self.nu, self.nt = system, structure, samples, nu, nt
        self.angles = list(system.angle_states)

    def rows(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        x, u, g = self.samples.rows(idx)
        labels = action_labels(self.structure, x, u, self.system.free_states)
        return x, state_features(x, self.angles), labels, g.reshape(len(idx), self.nu * self.nt)

    def normalise(self) -> tuple[Normalisation, float, np.ndarray, np.ndarray]:
        """One pass over the rows: (normalisation, std of Ũ's labels (all entries), std of G̃'s per
        parameter (n_theta,), std of the states (nx,))."""
        feats, labels_u, labels_g, per_theta, spread = Moments(), Moments(), Moments(), Moments(), Moments()
        for i in range(0, len(self.samples), STATS_CHUNK_ROWS):
            chunk = np.arange(i, min(i + STATS_CHUNK_ROWS, len(self.samples)))
            x, f, r, g = self.rows(chunk)
            feats.add(f)
            labels_u.add(r.reshape(-1, 1))
            labels_g.add(g)
            per_theta.add(g.reshape(-1, self.nt))
            spread.add(x)
        in_mean, in_scale = feats.mean, feats.std + 1e-9
        # a free state (the OCP ignores it, e.g. the wheelbot's reaction-wheel angle, which grows
        # without bound as the wheel spins) must not be an input: its features are scaled to ~0, so
        # that the policy cannot extrapolate on it at values the data never held
        for i in feature_columns(self.system, self.system.free_states):
            in_mean[i], in_scale[i] = 0.0, FREE_STATE_SCALE
        u_scale = action_scale(self.system, self.structure)
        norm = Normalisation(in_mean, in_scale, np.zeros(self.nu), u_scale, labels_g.mean, 3 * labels_g.std + 1e-12)
        return norm, float(labels_u.std[0]), per_theta.std, spread.std


class Targets:
    """The networks' normalised inputs and targets under a :class:`Normalisation`."""

    def __init__(self, norm: Normalisation, sensitivity_clip: float) -> None:
        self.norm, self.clip = norm, sensitivity_clip

    def inputs(self, feats: np.ndarray) -> np.ndarray:
        return (feats - self.norm.input_mean) / self.norm.input_scale

    def action(self, r: np.ndarray) -> np.ndarray:
        return (r - self.norm.u_mean) / self.norm.u_scale

    def sensitivity(self, g_flat: np.ndarray) -> np.ndarray:
        return np.clip((g_flat - self.norm.g_mean) / self.norm.g_scale, -self.clip, self.clip)


def split(n: int, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(training, held-out) sample indices of a seeded shuffle of n samples."""
    order = rng.permutation(n)
    n_val = max(1, round(val_fraction * n))
    return order[n_val:], order[:n_val]


def train(
    data: TrainingData,
    settings: TrainingSettings,
    on_epoch: Callable[[dict], None] | None = None,
    provenance: Provenance | None = None,
    init: ModelCard | None = None,
) -> TrainedModel:
    """Train Ũ and G̃ on ``data`` with ``settings`` (network fields left unset: the data's system's,
    see :meth:`TrainingSettings.for_system`); deterministic for a seed (single-threaded torch).

    ``init``: a warm start, from a model of the same system, structure and networks (a campaign's
    best model so far, trained on part of ``data``): both networks start from its weights and keep
    its normalisation, so that its weights mean what they meant; else :class:`InvalidInputError`."""
    import torch

    meta = data.metadata
    system = get_system(meta["system"])
    st = settings.for_system(system)
    torch.manual_seed(st.seed)
    torch.set_num_threads(1)
    rng = np.random.default_rng(st.seed)
    tr, va = split(len(data.states), st.val_fraction, rng)
    sobolev = st.sobolev_weight > 0
    if sobolev and data.dx0 is None:
        raise InvalidInputError("sobolev_weight", "needs datasets that store du0_dx0 (schema 2 and later)")
    # images after the split: an image of a held-out sample in the training set would leak it
    region = meta.get("region") or {"lower": system.default_region.lower, "upper": system.default_region.upper}
    samples = MirroredSamples(
        data.states,
        data.u0,
        data.g0,
        system,
        rng,
        (region["lower"], region["upper"]),
        st.augment,
        index=tr,
        dx0=data.dx0 if sobolev else None,
    )
    structure, control_dt = policy_structure(system, st.structure, meta["dt"])
    nu, nt = data.g0.shape[1], data.g0.shape[2]
    labelled = LabelledRows(system, structure, samples, nu, nt)
    norm, std_u, std_g, state_spread = labelled.normalise()
    if init is not None:
        _check_warm_start(init, system, st, structure, control_dt)
        norm = init.normalisation
    targets = Targets(norm, st.sensitivity_clip)
    # Jacobians per Ũ's scale and per spread of each state
    j_scale = np.asarray(norm.u_scale, float)[:, None] / state_spread[None, :]
    slopes = StateSlopes(labelled.angles, norm, j_scale, st.loss, nu, nt)
    theta_rng = np.random.default_rng([st.seed, 1])

    def jacobian_targets(jac: np.ndarray) -> np.ndarray:
        return action_label_jacobian(structure, jac, system.free_states) / j_scale

    def draw_dtheta(n: int) -> np.ndarray:
        """Δθ (n, n_theta) uniform in the parameter bounds, for the smoothness term."""
        return theta_rng.uniform(-system.theta_bound, system.theta_bound, size=(n, nt))

    def action_batch(idx: np.ndarray) -> tuple[np.ndarray, ...]:
        x, f, r, _ = labelled.rows(idx)
        if not sobolev:
            return targets.inputs(f), targets.action(r)
        return targets.inputs(f), targets.action(r), x, jacobian_targets(samples.jacobians(idx))

    def sensitivity_batch(idx: np.ndarray) -> tuple[np.ndarray, ...]:
        x, f, _, g = labelled.rows(idx)
        if st.sensitivity_smoothness <= 0:
            return targets.inputs(f), targets.sensitivity(g)
        return targets.inputs(f), targets.sensitivity(g), x, draw_dtheta(len(idx))

    x_va = data.states[va]
    z_va = targets.inputs(state_features(x_va, labelled.angles))
    yu_va = targets.action(action_labels(structure, x_va, data.u0[va], system.free_states))
    yg_va = targets.sensitivity(data.g0[va].reshape(len(va), nu * nt))

    t0 = time.perf_counter()
    action, hist_u = fit_network(
        st.action_network,
        len(samples),
        action_batch,
        z_va,
        yu_va,
        st,
        "action",
        on_epoch,
        slopes.sobolev if sobolev else None,
        (x_va, jacobian_targets(data.dx0[va])) if sobolev else (),  # type: ignore[index]
        st.sobolev_weight,
        torch_network(init.action_net) if init is not None else None,
    )
    smooth = st.sensitivity_smoothness > 0
    sens, hist_g = fit_network(
        st.sensitivity_network,
        len(samples),
        sensitivity_batch,
        z_va,
        yg_va,
        st,
        "sensitivity",
        on_epoch,
        slopes.smoothness if smooth else None,
        (x_va, draw_dtheta(len(va))) if smooth else (),
        st.sensitivity_smoothness,
        torch_network(init.sensitivity_net) if init is not None else None,
    )
    train_time = time.perf_counter() - t0

    card = system_card(
        system,
        control_dt,
        norm,
        card_network(action, st.action_network.activation),
        card_network(sens, st.sensitivity_network.activation),
        structure=structure,
        settings=st.model_dump(mode="json"),
        history=tuple(hist_u + hist_g),
        provenance=provenance,
    )
    dx0_va = None if data.dx0 is None else data.dx0[va]
    metrics = held_out_metrics(card, x_va, data.u0[va], data.g0[va], (std_u, std_g), dx0_va)
    metrics.update(
        {
            "n_train": len(tr),
            "n_train_augmented": len(samples),
            "n_val": len(va),
            "train_time_s": train_time,
            "epochs_action": len(hist_u),
            "epochs_sensitivity": len(hist_g),
        }
    )
    state = {"action": action.state_dict(), "sensitivity": sens.state_dict()}
    return TrainedModel(replace(card, metrics=metrics), state)


def _check_warm_start(
    init: ModelCard, system: System, st: TrainingSettings, structure: PolicyStructure, control_dt: float
) -> None:
    """That ``init`` can start a training with settings ``st`` (filled for ``system``): the same
    system, structure, period and networks (layers, activation, linear skip)."""
    if init.system != system.name:
        raise InvalidInputError("init_model", f"a {init.system} model cannot start a {system.name} training")
    if type(init.structure) is not type(structure) or abs(init.control_dt - control_dt) > 1e-12:
        raise InvalidInputError(
            "init_model", f"its structure runs every {init.control_dt} s, this training's every {control_dt} s"
        )
    check_init_networks(init, st)


def check_init_networks(init: ModelCard, st: TrainingSettings, field: str = "init_model") -> None:
    """That ``init``'s two networks have the layers, activation and linear skip of settings ``st``
    (filled by :meth:`TrainingSettings.for_system`), else :class:`InvalidInputError` on ``field``."""
    for name, net, want in (
        ("action", init.action_net, st.action_network),
        ("sensitivity", init.sensitivity_net, st.sensitivity_network),
    ):
        if _shape(net) != (tuple(want.hidden), want.activation, want.skip):
            raise InvalidInputError(
                field,
                f"its {name} network {_shape(net)} is not this training's {tuple(want.hidden)}, "
                f"{want.activation}, skip {want.skip}",
            )


def _shape(net: Network) -> tuple[tuple[int, ...], str, bool]:
    return tuple(net.hidden), net.activation, net.skip is not None
