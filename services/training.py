"""Training of the two networks of the parameter-adaptive AMPC from a synthesis dataset.

Action network Ũ: state features → the first input u*_0 (nu). The first input is what the
robot applies at every control step; the N-step trajectory would spend the network's capacity
on inputs that are never applied. Sensitivity network G̃: state features → ∂u*_0/∂θ
(nu × n_theta), trained on normalised targets (mean, 3·std per entry, clipped to ±clip).

In an ``lqr_residual`` structure (a system's :attr:`System.policy_structure`) Ũ learns the
residual r* = u*_0 − u_fb(x0) instead, computed here from the stored u*_0 (u_fb = −K x0, K fixed,
so G̃'s label ∂r*/∂θ = ∂u*_0/∂θ is unchanged), and the card runs at the system's period.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.dataset as pads

from services.dataset_store import TRAINING_COLUMNS, Dataset, column_matrix
from workers.errors import DatasetError, InvalidInputError
from workers.model_card import (
    ACTIVATIONS,
    AmpcStructure,
    LqrResidualStructure,
    ModelCard,
    Network,
    Normalisation,
    PolicyStructure,
    Provenance,
    layer_activations,
)
from workers.policy import AmpcPolicy, feedback_input, state_features
from workers.systems import get_system
from workers.systems.base import System
from workers.systems.defaults import NetworkSettings

STRUCTURE_OPTIONS = ("system", "ampc")
"""Values of the training option ``structure`` (see :attr:`TrainingSettings.structure`)."""


@dataclass(frozen=True)
class TrainingSettings:
    """Everything that decides a training run. The networks here are a small generic default;
    the pipeline fills those a request leaves unset from the system's (:attr:`System.networks`)."""

    action: NetworkSettings = field(default_factory=lambda: NetworkSettings((64, 64, 64, 64)))
    """Ũ(s) ≈ u*_0(s; θ_nom)."""
    sensitivity: NetworkSettings = field(default_factory=lambda: NetworkSettings((64,) * 6, lr=2e-3))
    """G̃(s) ≈ ∂u*_0/∂θ(s; θ_nom)."""
    epochs: int = 400
    """Upper bound on epochs per network."""
    batch_size: int = 512
    patience: int = 40
    """Early stopping: epochs without a better validation loss."""
    val_fraction: float = 0.1
    """Held-out share (by sample, after a seeded shuffle)."""
    loss: str = "l1.5"
    """l1.5: mean|e|^1.5 + 0.1 mean|e| on normalised targets (robust to the kinks of u*); or mse."""
    sensitivity_clip: float = 2.0
    """Normalised sensitivity targets are clipped to ±this (outliers at active-set changes)."""
    weight_decay: float = 1e-4
    structure: str = "system"
    """The structure around the networks: ``system`` the system's own (:attr:`System.policy_structure`
    at :attr:`System.policy_dt`, e.g. the wheelbot's deployed LQR plus the bounded residual), or
    ``ampc`` the plain AMPC at the OCP's dt, for comparison."""
    sobolev_weight: float = 0.0
    """Weight of the Sobolev term of Ũ's loss: its Jacobian ∂Ũ/∂x (autograd through the features)
    is also fitted to the stored ∂u*_0/∂x0 (plus the feedback's K around an ``lqr_residual``), in
    Ũ's output scale per training spread of each state (the value loss's units). 0: off; needs
    datasets with du0_dx0 (schema 2 and later)."""
    sensitivity_smoothness: float = 0.0
    """Weight of a penalty on the slope of G̃'s correction in the state, ∂(G̃(s)Δθ)/∂s for a
    Δθ drawn uniformly in the parameter bounds per batch (in Ũ's units, like the Sobolev term),
    towards 0. Told a θ far from θ_nom, that slope adds to the feedback gain; no label constrains
    it (the data hold ∂u*/∂θ at θ_nom only). 0: off."""
    augment: bool = True
    """Add the mirror images of the training samples under the system's symmetries
    (:attr:`System.symmetries`; exact labels, free states redrawn). No effect without any."""
    seed: int = 0

    def validate(self) -> None:
        for name, net in (("action", self.action), ("sensitivity", self.sensitivity)):
            if not net.hidden or any(w <= 0 for w in net.hidden):
                raise InvalidInputError(f"{name}.hidden", "needs at least one positive layer width")
            if net.activation not in ACTIVATIONS:
                raise InvalidInputError(f"{name}.activation", f"must be one of {', '.join(ACTIVATIONS)}")
            if not 0 < net.lr < 1:
                raise InvalidInputError(f"{name}.lr", "must lie in (0, 1)")
        if self.epochs <= 0 or self.batch_size <= 0 or self.patience <= 0:
            raise InvalidInputError("epochs", "epochs, batch_size and patience must be positive")
        if not 0 < self.val_fraction < 0.5:
            raise InvalidInputError("val_fraction", "must lie in (0, 0.5)")
        if self.loss not in ("l1.5", "mse"):
            raise InvalidInputError("loss", "must be l1.5 or mse")
        if not 0.0 <= self.sobolev_weight <= 1e3:
            raise InvalidInputError("sobolev_weight", "must lie in [0, 1000]")
        if not 0.0 <= self.sensitivity_smoothness <= 1e3:
            raise InvalidInputError("sensitivity_smoothness", "must lie in [0, 1000]")
        if self.structure not in STRUCTURE_OPTIONS:
            raise InvalidInputError("structure", f"must be one of {', '.join(STRUCTURE_OPTIONS)}")


def with_network_defaults(options: dict, system: str) -> dict:
    """Training options (the fields of a training request) with every unset network field
    filled from the system's defaults, so that a stored request says exactly what was trained."""
    nets = get_system(system).networks
    action, sens = nets.action, nets.sensitivity
    filled = {
        "activation": action.activation,
        "action_hidden": list(action.hidden),
        "sensitivity_hidden": list(sens.hidden),
        "action_lr": action.lr,
        "sensitivity_lr": sens.lr,
        "linear_skip": action.skip,
    }
    return {**options, **{k: v for k, v in filled.items() if options.get(k) is None}}


def settings_from_options(options: dict) -> TrainingSettings:
    """The settings of filled training options (see :func:`with_network_defaults`); fields
    that are absent keep the :class:`TrainingSettings` defaults."""
    skip = bool(options.get("linear_skip"))
    base = TrainingSettings()
    return TrainingSettings(
        action=NetworkSettings(tuple(options["action_hidden"]), options["activation"], options["action_lr"], skip),
        sensitivity=NetworkSettings(
            tuple(options["sensitivity_hidden"]), options["activation"], options["sensitivity_lr"], skip
        ),
        **{
            k: options.get(k, getattr(base, k))
            for k in (
                "epochs",
                "batch_size",
                "patience",
                "loss",
                "structure",
                "sobolev_weight",
                "sensitivity_smoothness",
                "seed",
            )
        },
    )


@dataclass
class TrainingData:
    """The ok samples of a dataset: states (M, nx), u0 (M, nu), g0 (M, nu, n_theta), and
    dx0 (M, nu, nx) = ∂u*_0/∂x0 where every dataset stores it (schema 2 and later), else None."""

    states: np.ndarray
    u0: np.ndarray
    g0: np.ndarray
    metadata: dict
    n_rows_total: int
    n_shards: int = 0
    """Committed shards read (of all datasets together)."""
    dx0: np.ndarray | None = None


SCAN_BATCH_ROWS = 8192
"""Rows per record batch of the training scan: the transient memory of loading is a batch of the
projected columns (~0.3 MB per 1000 rows of a wheelbot dataset, ~16 MB of a version-1 dataset,
whose full trajectories must be read to take their first step)."""


def _load_one(dataset_dir: Path) -> TrainingData:
    """The ok rows' x0, u*_0 and ∂u*_0/∂θ of one dataset, streamed batch by batch into arrays of
    their final size: only those columns (and status) of the committed shard files are read."""
    ds = Dataset(Path(dataset_dir))
    entries = ds.manifest()  # one snapshot: shards committed while we read are left for the next round
    if not entries:
        raise DatasetError(str(dataset_dir), "has no finished shard to train on")
    arrow = ds.arrow_dataset(entries)
    meta = json.loads(arrow.schema.metadata[b"paampc"])
    nx, nu, nt = len(meta["state_names"]), len(meta["input_names"]), len(meta["parameter_names"])
    # version-1 datasets have no flat first-step columns: the first step leads each row of the
    # trajectories (row-major (N, nu) and (N, nu, n_theta)), so its first nu and nu·n_theta values
    flat = "u0" in arrow.schema.names
    columns = list(TRAINING_COLUMNS) if flat else ["x0", "u_opt", "du_dtheta"]
    ok = pads.field("status") == "ok"
    n_ok = arrow.count_rows(filter=ok)
    states, u, g = np.empty((n_ok, nx)), np.empty((n_ok, nu)), np.empty((n_ok, nu * nt))
    dx0 = np.empty((n_ok, nu * nx)) if flat else None
    start = 0
    # little readahead: pyarrow's default (16 batches of 4 files) would hold ~1 GB of a version-1
    # dataset's trajectories at once
    batches = arrow.to_batches(
        columns=columns, filter=ok, batch_size=SCAN_BATCH_ROWS, batch_readahead=2, fragment_readahead=2
    )
    for batch in batches:
        stop = start + batch.num_rows
        states[start:stop] = column_matrix(batch.column(0))
        u[start:stop] = column_matrix(batch.column(1))[:, :nu]
        g[start:stop] = column_matrix(batch.column(2))[:, : nu * nt]
        if dx0 is not None:
            dx0[start:stop] = column_matrix(batch.column(3))
        start = stop
    n_rows = sum(e.n_rows for e in entries.values())
    jac = None if dx0 is None else dx0.reshape(n_ok, nu, nx)
    return TrainingData(states, u, g.reshape(n_ok, nu, nt), meta, n_rows, len(entries), jac)


def load_training_data(dataset_dirs: Path | list[Path]) -> TrainingData:
    """Only committed shards (the manifest) and only ``ok`` rows, of one or several datasets of
    the same system and OCP."""
    dirs = [dataset_dirs] if isinstance(dataset_dirs, (str, Path)) else list(dataset_dirs)
    parts = [_load_one(d) for d in dirs]
    first = parts[0].metadata
    for d, part in zip(dirs[1:], parts[1:], strict=True):
        for key in ("system", "dt", "horizon", "parameter_names", "theta_nominal"):
            if part.metadata[key] != first[key]:
                raise DatasetError(str(d), f"differs from {dirs[0]} in {key}; datasets must share system and OCP")
    n_ok = sum(len(p.states) for p in parts)
    if n_ok < 10:
        raise DatasetError(str(dirs[0]), f"has only {n_ok} ok samples; need at least 10")
    return TrainingData(
        np.concatenate([p.states for p in parts]),
        np.concatenate([p.u0 for p in parts]),
        np.concatenate([p.g0 for p in parts]),
        {**first, "datasets": [str(d) for d in dirs]},
        sum(p.n_rows_total for p in parts),
        sum(p.n_shards for p in parts),
        None if any(p.dx0 is None for p in parts) else np.concatenate([p.dx0 for p in parts]),  # type: ignore[misc]
    )


class MirroredSamples:
    """Training samples followed by their images under each of the system's symmetries S, as
    virtual rows built on demand: row k·M + b is sample b under symmetry k (k = 0: itself), with
    states S s, inputs S_u u*, sensitivities S_u ∂u*/∂θ (θ itself does not change) and the free
    states redrawn uniformly in the region. Nothing of size (1 + n_sym)·M is ever materialised:
    at the paper's 3.5 M wheelbot rows the images alone would be 3.4 GB.

    states, u0, g0: (R, nx), (R, nu), (R, nu, n_theta) arrays of which ``index`` (M,) picks the
    samples (default all R), so a split needs no copy; ``rows`` (idx) → arrays of len(idx) rows.
    dx0: (R, nu, nx) ∂u*_0/∂x0 or None; its image is S_u (∂u*_0/∂x0) S (``jacobians``).
    """

    def __init__(
        self,
        states: np.ndarray,
        u0: np.ndarray,
        g0: np.ndarray,
        system: System,
        rng: np.random.Generator,
        region: tuple[tuple[float, ...], tuple[float, ...]],
        symmetric: bool = True,
        index: np.ndarray | None = None,
        dx0: np.ndarray | None = None,
    ) -> None:
        self.states, self.u0, self.g0, self.dx0 = states, u0, g0, dx0
        self.index = np.arange(len(states)) if index is None else np.asarray(index)
        self.n = len(self.index)
        syms = system.symmetries if symmetric else ()
        self.state_signs = np.array([np.ones(system.nx)] + [s for s, _ in syms], dtype=float)
        self.input_signs = np.array([np.ones(u0.shape[1])] + [u for _, u in syms], dtype=float)
        self.free_states = list(system.free_states) if syms else []
        lo, hi = np.asarray(region[0], dtype=float), np.asarray(region[1], dtype=float)
        # per image the free states' redraws, (n_sym, n_free, M): 8 bytes per image and free state
        self.free_values = np.array(
            [[rng.uniform(lo[i], hi[i], self.n) for i in self.free_states] for _ in syms]
        ).reshape(len(syms), len(self.free_states), self.n)

    def __len__(self) -> int:
        return len(self.state_signs) * self.n

    def rows(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(states (m, nx), u0 (m, nu), g0 (m, nu, n_theta)) of virtual rows ``idx`` (m,)."""
        k, b = np.divmod(np.asarray(idx), self.n)
        rows = self.index[b]
        x = self.states[rows] * self.state_signs[k]
        image = k > 0
        for j, i in enumerate(self.free_states):
            x[image, i] = self.free_values[k[image] - 1, j, b[image]]
        su = self.input_signs[k]
        return x, self.u0[rows] * su, self.g0[rows] * su[:, :, None]

    def jacobians(self, idx: np.ndarray) -> np.ndarray:
        """∂u*_0/∂x0 (m, nu, nx) of virtual rows ``idx``: u' = S_u u*(S x) gives S_u J S."""
        if self.dx0 is None:
            raise DatasetError("du0_dx0", "the datasets do not store ∂u*_0/∂x0 (schema 1)")
        k, b = np.divmod(np.asarray(idx), self.n)
        return self.dx0[self.index[b]] * self.input_signs[k][:, :, None] * self.state_signs[k][:, None, :]


class _Moments:
    """Column means and population standard deviations of rows fed chunk by chunk (Chan et al.'s
    pairwise update), equal to ``mean(0)``/``std(0)`` of the concatenation up to rounding."""

    def __init__(self) -> None:
        self.count, self.mean, self.m2 = 0, 0.0, 0.0

    def add(self, rows: np.ndarray) -> None:
        n, mean = len(rows), rows.mean(0)
        delta, total = mean - self.mean, self.count + n
        self.m2 = self.m2 + ((rows - mean) ** 2).sum(0) + delta**2 * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / self.count)


STATS_CHUNK_ROWS = 65536
"""Virtual training rows per chunk of the normalisation pass over :class:`MirroredSamples`."""


def _mlp(n_in: int, n_out: int, net: NetworkSettings):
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


def _loss(kind: str):
    def l15(pred, target):
        e = (pred - target).abs()
        return (e**1.5).mean() + 0.1 * e.mean()

    def mse(pred, target):
        return ((pred - target) ** 2).mean()

    return l15 if kind == "l1.5" else mse


def _torch_inputs(states, angles: list[int], in_mean, in_scale):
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


def _fit(
    net_settings: NetworkSettings,
    n_train: int,
    batch: Callable[[np.ndarray], tuple[np.ndarray, ...]],
    x_va: np.ndarray,
    y_va: np.ndarray,
    st: TrainingSettings,
    name: str,
    on_epoch: Callable[[dict], None] | None,
    slope: Callable[..., Any] | None = None,
    slope_va: tuple[np.ndarray, ...] = (),
    slope_weight: float = 0.0,
):
    """AdamW with a cosine schedule and early stopping over ``n_train`` rows whose (inputs,
    targets, *extra) ``batch`` builds from row indices; returns (best model, history).
    ``slope(model, *extra)``: a loss term on the network's slope in the state (Ũ's Sobolev term,
    G̃'s smoothness) added with ``slope_weight`` (and on the validation rows, with ``slope_va``),
    so that early stopping sees it too."""
    import torch

    model = _mlp(x_va.shape[1], y_va.shape[1], net_settings)
    opt = torch.optim.AdamW(model.parameters(), lr=net_settings.lr, weight_decay=st.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=st.epochs, eta_min=0.05 * net_settings.lr)
    loss_fn = _loss(st.loss)
    xv, yv = torch.from_numpy(x_va), torch.from_numpy(y_va)
    gen = torch.Generator().manual_seed(st.seed)
    best, best_state, stale, history = math.inf, None, 0, []
    for epoch in range(st.epochs):
        model.train()
        perm = torch.randperm(n_train, generator=gen).numpy()
        total = 0.0
        for i in range(0, n_train, st.batch_size):
            idx = perm[i : i + st.batch_size]
            x, y, *extra = batch(idx)
            opt.zero_grad()
            loss = loss_fn(model(torch.from_numpy(x)), torch.from_numpy(y))
            if slope is not None:
                loss = loss + slope_weight * slope(model, *extra)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        sched.step()
        model.eval()
        with torch.no_grad():
            val = float(loss_fn(model(xv), yv))
        if slope is not None:  # needs autograd through the inputs, so outside no_grad
            val += slope_weight * float(slope(model, *slope_va).detach())
        record = {"network": name, "epoch": epoch, "train_loss": total / n_train, "val_loss": val}
        history.append(record)
        if on_epoch:
            on_epoch(record)
        if val < best - 1e-9:
            best, stale = val, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
            if stale >= st.patience:
                break
    model.load_state_dict(best_state)
    return model, history


def card_network(model, activation: str) -> Network:
    """The card's description of a torch MLP built by :func:`_mlp` (weights copied out)."""
    import torch

    body = model if isinstance(model, torch.nn.Sequential) else model.body
    linear = [m for m in body if isinstance(m, torch.nn.Linear)]
    return Network(
        activation,
        tuple(m.weight.detach().numpy().copy() for m in linear),
        tuple(m.bias.detach().numpy().copy() for m in linear),
        None if body is model else model.skip.weight.detach().numpy().copy(),
    )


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


def _feature_columns(system: System, states: tuple[int, ...]) -> list[int]:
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


def _action_scale(system: System, structure: PolicyStructure) -> np.ndarray:
    """(nu,) normalisation of Ũ's outputs: the residual's clip, or the input bounds."""
    if isinstance(structure, LqrResidualStructure):
        return np.asarray(structure.residual_limit)
    return np.maximum(np.abs(np.asarray(system.u_min)), np.abs(np.asarray(system.u_max)))


@dataclass
class TrainedModel:
    """Result of a training run: the model card (networks, metrics, history; no validation yet)
    and the torch state dicts of both networks."""

    card: ModelCard
    torch_state: dict


def train(
    data: TrainingData,
    settings: TrainingSettings | None = None,
    on_epoch: Callable[[dict], None] | None = None,
    provenance: Provenance | None = None,
) -> TrainedModel:
    """Train Ũ and G̃ on ``data``; deterministic for a seed (single-threaded torch)."""
    import torch

    st = settings or TrainingSettings()
    st.validate()
    torch.manual_seed(st.seed)
    torch.set_num_threads(1)
    meta = data.metadata
    system = get_system(meta["system"])
    angles = list(system.angle_states)
    rng = np.random.default_rng(st.seed)
    order = rng.permutation(len(data.states))
    n_val = max(1, round(st.val_fraction * len(data.states)))
    va, tr = order[:n_val], order[n_val:]
    # images after the split: an image of a held-out sample in the training set would leak it
    region = meta.get("region") or {"lower": system.default_region.lower, "upper": system.default_region.upper}
    bounds = (region["lower"], region["upper"])
    sobolev = st.sobolev_weight > 0
    if sobolev and data.dx0 is None:
        raise InvalidInputError("sobolev_weight", "needs datasets that store du0_dx0 (schema 2 and later)")
    dx0 = data.dx0 if sobolev else None
    samples = MirroredSamples(data.states, data.u0, data.g0, system, rng, bounds, st.augment, index=tr, dx0=dx0)
    structure, control_dt = policy_structure(system, st.structure, meta["dt"])
    nu, nt = data.g0.shape[1], data.g0.shape[2]
    free = system.free_states

    def features_and_labels(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(states, features, action labels, sensitivity labels) of virtual rows ``idx``."""
        # the labels at the (mirrored) states themselves: u_fb depends on the redrawn free states
        x, u, g = samples.rows(idx)
        return x, state_features(x, angles), action_labels(structure, x, u, free), g.reshape(len(idx), nu * nt)

    # normalisation and the training labels' spread, in one pass over the virtual rows
    feats, labels_u, labels_g, per_theta, state_spread = _Moments(), _Moments(), _Moments(), _Moments(), _Moments()
    for i in range(0, len(samples), STATS_CHUNK_ROWS):
        chunk = np.arange(i, min(i + STATS_CHUNK_ROWS, len(samples)))
        _, f, r, g = features_and_labels(chunk)
        feats.add(f)
        labels_u.add(r.reshape(-1, 1))
        labels_g.add(g)
        per_theta.add(g.reshape(-1, nt))
        state_spread.add(samples.rows(chunk)[0])
    in_mean, in_scale = feats.mean, feats.std + 1e-9
    # a free state (the OCP ignores it, e.g. the wheelbot's reaction-wheel angle, which grows
    # without bound as the wheel spins) must not be an input: its features are scaled to ~0, so
    # that the policy cannot extrapolate on it at values the data never held
    for i in _feature_columns(system, system.free_states):
        in_mean[i], in_scale[i] = 0.0, FREE_STATE_SCALE
    u_mean = np.zeros(nu)
    u_scale = _action_scale(system, structure)
    g_mean, g_scale = labels_g.mean, 3 * labels_g.std + 1e-12

    def inputs(feats: np.ndarray) -> np.ndarray:
        return (feats - in_mean) / in_scale

    def targets(r: np.ndarray, g_flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        yg = np.clip((g_flat - g_mean) / g_scale, -st.sensitivity_clip, st.sensitivity_clip)
        return (r - u_mean) / u_scale, yg

    # slopes in the units the networks see: output per Ũ's scale, state per its spread (the
    # slope's share of Ũ's range across one spread of the state), the value loss's units
    j_scale = np.asarray(u_scale, float)[:, None] / state_spread.std[None, :]
    t_mean, t_scale = torch.from_numpy(in_mean), torch.from_numpy(in_scale)
    t_u_scale, t_j_scale = torch.from_numpy(np.asarray(u_scale, float)), torch.from_numpy(j_scale)
    jac_loss = _loss(st.loss)

    def input_jacobian(y, xs):
        """∂y/∂x (B, nu, nx) of outputs y (B, nu) built from states xs, kept differentiable."""
        rows = [torch.autograd.grad(y[:, j].sum(), xs, create_graph=True)[0] for j in range(nu)]
        return torch.stack(rows, dim=1)

    sobolev_term = None
    if sobolev:

        def jacobian_targets(jac: np.ndarray) -> np.ndarray:
            return action_label_jacobian(structure, jac, free) / j_scale

        def sobolev_term(model, states: np.ndarray, target: np.ndarray):
            xs = torch.from_numpy(states).requires_grad_(True)
            jac = input_jacobian(model(_torch_inputs(xs, angles, t_mean, t_scale)), xs) * t_u_scale[None, :, None]
            return jac_loss(jac / t_j_scale, torch.from_numpy(target))

    smoothness_term = None
    smooth = st.sensitivity_smoothness > 0
    theta_rng = np.random.default_rng([st.seed, 1])

    def draw_dtheta(n: int) -> np.ndarray:
        """Δθ (n, n_theta) uniform in the parameter bounds, for the smoothness term."""
        return theta_rng.uniform(-system.theta_bound, system.theta_bound, size=(n, nt))

    if smooth:
        t_g_scale = torch.from_numpy(np.asarray(g_scale, float))

        def smoothness_term(model, states: np.ndarray, dtheta: np.ndarray):
            xs = torch.from_numpy(states).requires_grad_(True)
            g = (model(_torch_inputs(xs, angles, t_mean, t_scale)) * t_g_scale).reshape(-1, nu, nt)
            correction = (g * torch.from_numpy(dtheta)[:, None, :]).sum(dim=2)  # G̃Δθ, input units
            jac = input_jacobian(correction, xs)
            return jac_loss(jac / t_j_scale, torch.zeros_like(jac))

    def action_batch(idx: np.ndarray) -> tuple[np.ndarray, ...]:
        x, f, r, g = features_and_labels(idx)
        if not sobolev:
            return inputs(f), targets(r, g)[0]
        return inputs(f), targets(r, g)[0], x, jacobian_targets(samples.jacobians(idx))

    def sensitivity_batch(idx: np.ndarray) -> tuple[np.ndarray, ...]:
        x, f, r, g = features_and_labels(idx)
        if not smooth:
            return inputs(f), targets(r, g)[1]
        return inputs(f), targets(r, g)[1], x, draw_dtheta(len(idx))

    x_va = data.states[va]
    z_va = inputs(state_features(x_va, angles))
    yu_va, yg_va = targets(action_labels(structure, x_va, data.u0[va], free), data.g0[va].reshape(len(va), nu * nt))

    t0 = time.perf_counter()
    sobolev_va = (x_va, jacobian_targets(data.dx0[va])) if sobolev else ()  # type: ignore[index]
    action, hist_u = _fit(
        st.action,
        len(samples),
        action_batch,
        z_va,
        yu_va,
        st,
        "action",
        on_epoch,
        sobolev_term,
        sobolev_va,
        st.sobolev_weight,
    )
    smooth_va = (x_va, draw_dtheta(len(va))) if smooth else ()
    sens, hist_g = _fit(
        st.sensitivity,
        len(samples),
        sensitivity_batch,
        z_va,
        yg_va,
        st,
        "sensitivity",
        on_epoch,
        smoothness_term,
        smooth_va,
        st.sensitivity_smoothness,
    )
    train_time = time.perf_counter() - t0

    card = system_card(
        system,
        control_dt,
        Normalisation(in_mean, in_scale, u_mean, u_scale, g_mean, g_scale),
        card_network(action, st.action.activation),
        card_network(sens, st.sensitivity.activation),
        structure=structure,
        settings=_settings_json(st),
        history=tuple(hist_u + hist_g),
        provenance=provenance,
    )
    metrics = held_out_metrics(
        card,
        x_va,
        data.u0[va],
        data.g0[va],
        (float(labels_u.std[0]), per_theta.std),
        None if data.dx0 is None else data.dx0[va],
    )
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


def _settings_json(st: TrainingSettings) -> dict:
    data = asdict(st)
    data["action"]["hidden"] = list(st.action.hidden)
    data["sensitivity"]["hidden"] = list(st.sensitivity.hidden)
    return data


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


def torch_policy(card: ModelCard):
    """π(s, θ) as a torch module (state (B, nx), θ (B, n_theta)) → u (B, nu), rebuilt from a
    card with its structure (see :class:`workers.policy.AmpcPolicy`): the reference the numpy,
    ONNX and C evaluators are checked against."""
    import torch

    def tensor(values) -> torch.Tensor:
        return torch.tensor(np.asarray(values), dtype=torch.float64)

    nu, nt = card.nu, card.n_theta

    def build(net: Network):
        skip = net.skip is not None
        model = _mlp(net.n_in, net.n_out, NetworkSettings(net.hidden, net.activation, skip=skip))
        body = model.body if skip else model
        linear = [m for m in body if isinstance(m, torch.nn.Linear)]
        with torch.no_grad():
            for m, w, b in zip(linear, net.weights, net.biases, strict=True):
                m.weight.copy_(tensor(w))
                m.bias.copy_(tensor(b))
            if skip:
                model.skip.weight.copy_(tensor(net.skip))
        return model

    structure = card.structure
    residual = isinstance(structure, LqrResidualStructure)

    class Ampc(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.action = build(card.action_net)
            self.sensitivity = build(card.sensitivity_net)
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
            z = _torch_inputs(state, self.angles, self.input_mean, self.input_scale)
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
