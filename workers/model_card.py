"""The model card: one typed, versioned description of a trained policy, and its one reader.

A card holds what every evaluator of the policy needs (numpy, torch, ONNX, C, robot-sim,
validation): the system's names and units, θ_nom and the bounds, the input features and their
normalisation, both networks, and the ``structure`` around the networks, plus what the training
recorded (settings, metrics, closed-loop validation, history, provenance). On disk it is
``model.json`` in a model directory; :func:`load_model_card` reads every version listed in
:data:`READABLE_VERSIONS`, :meth:`ModelCard.to_json` writes :data:`CARD_VERSION`.

Version 1 (the first release) has no units of states and inputs, no ``structure`` (it was always
the AMPC's), no ``input_features``, and its provenance named one dataset (``dataset_dir``) when
written by the training service. Version 2's ``structure`` is a union told apart by ``kind``
(``ampc``, ``lqr_residual``); a new kind extends it without a new version, and a reader that does
not know a kind refuses the card with a :class:`ModelError` naming it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from workers.errors import InvalidInputError
from workers.structures import AmpcStructure, PolicyStructure, structure_from_json

CARD_VERSION = 2
"""Format version :meth:`ModelCard.to_json` writes."""
READABLE_VERSIONS = (1, 2)
"""Format versions :func:`card_from_json` reads."""
CARD_FILE = "model.json"
"""Name of the card in a model directory."""

ACTIVATIONS = ("tanh", "relu", "gelu", "relu-tanh")
"""Names a network's ``activation`` may take; ``relu-tanh`` is the paper's mix (see
:func:`layer_activations`)."""


class ModelError(InvalidInputError):
    """A model (directory or model.json) that cannot be used: missing, unreadable, of an
    unsupported format version, inconsistent, or of another system than asked for.

    Attributes:
        field: the input that named the model (``"model"``, ``"policy_model"``).
        path: the model directory or file as given (``"<memory>"`` for a card parsed from JSON).
        reason: what is wrong with it.
    """

    def __init__(self, path: str, reason: str, field: str = "model") -> None:
        super().__init__(field, reason)
        self.path = path


def layer_activations(activation: str, n_hidden: int) -> list[str]:
    """The activation after each of ``n_hidden`` hidden layers. ``relu-tanh``: ReLU in the first
    half, tanh in the second (the larger half when odd). The paper says only "a mixture of tanh and
    ReLU"; ReLU layers first cut the input space into pieces cheaply, the tanh layers last keep the
    output smooth where u* and its sensitivities are smooth."""
    if activation not in ACTIVATIONS:
        raise InvalidInputError("activation", f"unknown activation {activation!r}; one of {', '.join(ACTIVATIONS)}")
    if activation != "relu-tanh":
        return [activation] * n_hidden
    n_relu = n_hidden // 2
    return ["relu"] * n_relu + ["tanh"] * (n_hidden - n_relu)


def feature_names(state_names: Sequence[str], angle_states: Sequence[int]) -> tuple[str, ...]:
    """Names of the networks' inputs: every state, each angle φ as (sin φ, cos φ), in state order
    (what :func:`workers.policy.state_features` computes)."""
    names: list[str] = []
    for i, name in enumerate(state_names):
        names += [f"sin({name})", f"cos({name})"] if i in angle_states else [name]
    return tuple(names)


def _vector(value: Any, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise InvalidInputError(name, f"needs {n} values, has shape {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class Network:
    """One MLP: dense layers with ``activation`` after every layer but the last (see
    :func:`layer_activations`), plus optionally a linear map of the input (``skip``)."""

    activation: str
    """One of :data:`ACTIVATIONS`."""
    weights: tuple[np.ndarray, ...]
    """Per layer (out, in)."""
    biases: tuple[np.ndarray, ...]
    """Per layer (out,)."""
    skip: np.ndarray | None = None
    """(out, in) weight of the linear skip connection, added to the output; None: none."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "weights", tuple(np.asarray(w, dtype=float) for w in self.weights))
        object.__setattr__(self, "biases", tuple(np.asarray(b, dtype=float) for b in self.biases))
        if self.skip is not None:
            object.__setattr__(self, "skip", np.asarray(self.skip, dtype=float))

    @property
    def n_in(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def n_out(self) -> int:
        return int(self.weights[-1].shape[0])

    @property
    def hidden(self) -> tuple[int, ...]:
        """Widths of the hidden layers."""
        return tuple(int(w.shape[0]) for w in self.weights[:-1])

    def check(self, name: str, n_in: int, n_out: int) -> None:
        """Raise :class:`InvalidInputError` (field ``<name>.…``) unless the layers chain from
        ``n_in`` inputs to ``n_out`` outputs."""
        if self.activation not in ACTIVATIONS:
            known = ", ".join(ACTIVATIONS)
            raise InvalidInputError(f"{name}.activation", f"unknown {self.activation!r}; one of {known}")
        if not self.weights or len(self.weights) != len(self.biases):
            raise InvalidInputError(f"{name}.weights", "needs at least one layer and one bias per layer")
        width = n_in
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
                raise InvalidInputError(
                    f"{name}.weights[{k}]", f"weight {w.shape} and bias {b.shape} do not follow a width of {width}"
                )
            width = w.shape[0]
        if width != n_out:
            raise InvalidInputError(f"{name}.weights", f"ends in {width} outputs, needs {n_out}")
        if self.skip is not None and self.skip.shape != (n_out, n_in):
            raise InvalidInputError(f"{name}.skip", f"has shape {self.skip.shape}, needs {(n_out, n_in)}")

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "activation": self.activation,
            "weights": [w.tolist() for w in self.weights],
            "biases": [b.tolist() for b in self.biases],
        }
        if self.skip is not None:
            out["skip"] = self.skip.tolist()
        return out

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Network:
        return cls(d["activation"], tuple(d["weights"]), tuple(d["biases"]), d.get("skip"))


@dataclass(frozen=True, eq=False)
class Normalisation:
    """Affine maps around the networks: z = (features − input_mean) / input_scale goes in;
    Ũ = y_u · u_scale + u_mean and G̃ = y_g · g_scale + g_mean come out."""

    input_mean: np.ndarray
    """(n_features,), in the features' units."""
    input_scale: np.ndarray
    """(n_features,)."""
    u_mean: np.ndarray
    """(nu,), input units."""
    u_scale: np.ndarray
    """(nu,)."""
    g_mean: np.ndarray
    """(nu · n_theta,): G̃ row-major (nu, n_theta), input units per unit of θ."""
    g_scale: np.ndarray
    """(nu · n_theta,)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, np.asarray(getattr(self, f.name), dtype=float))

    def check(self, n_features: int, nu: int, n_theta: int) -> None:
        for name, n in (("input", n_features), ("u", nu), ("g", nu * n_theta)):
            for part in ("mean", "scale"):
                _vector(getattr(self, f"{name}_{part}"), n, f"normalisation.{name}_{part}")

    def to_json(self) -> dict[str, list[float]]:
        return {f.name: getattr(self, f.name).tolist() for f in fields(self)}


@dataclass(frozen=True)
class Provenance:
    """Where a trained model came from; the same keys whoever trained it."""

    datasets: tuple[str, ...]
    """The dataset directories trained on."""
    dataset_rows: int
    """Rows of their committed shards, failed samples included."""
    ok_rows: int
    """Rows trained and held out on (status ok)."""
    seed: int
    """Seed of the training."""
    code_version: str | None
    """paampc version that synthesised the data."""
    git_commit: str | None
    """Commit of the code that trained; None where it is not a git checkout."""
    init_model: str | None = None
    """The model (its model.json) whose networks and normalisation the training started from; None:
    from scratch."""

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Provenance:
        # version 1: the training service wrote one dataset_dir and no commit
        datasets = d["datasets"] if "datasets" in d else [d["dataset_dir"]]
        return cls(
            tuple(str(p) for p in datasets),
            int(d["dataset_rows"]),
            int(d["ok_rows"]),
            int(d["seed"]),
            d.get("code_version"),
            d.get("git_commit") or None,
            d.get("init_model"),
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "datasets": list(self.datasets),
            "dataset_rows": self.dataset_rows,
            "ok_rows": self.ok_rows,
            "seed": self.seed,
            "code_version": self.code_version,
            "git_commit": self.git_commit,
            "init_model": self.init_model,
        }


@dataclass(frozen=True, eq=False)
class ModelCard:
    """A trained policy and what is known about it. Construction checks that every shape agrees
    (:class:`InvalidInputError` with the field otherwise)."""

    system: str
    """Registered system name."""
    state_names: tuple[str, ...]
    state_units: tuple[str, ...] | None
    """None: not recorded (version 1)."""
    input_names: tuple[str, ...]
    input_units: tuple[str, ...] | None
    """None: not recorded (version 1)."""
    parameter_names: tuple[str, ...]
    parameter_units: tuple[str, ...]
    theta_nominal: np.ndarray
    """θ_nom (n_theta,), in the parameters' units."""
    theta_bound: np.ndarray
    """(n_theta,): the paper's tuning box θ_nom ± theta_bound."""
    u_min: np.ndarray
    """(nu,), input units."""
    u_max: np.ndarray
    """(nu,), input units."""
    control_dt: float
    """Control period [s]: the policy is evaluated once per period."""
    angle_states: tuple[int, ...]
    """Indices of the states that are angles; each enters the networks as (sin, cos)."""
    normalisation: Normalisation
    action_net: Network
    """Ũ: (n_features,) → (nu,) normalised."""
    sensitivity_net: Network
    """G̃: (n_features,) → (nu · n_theta,) normalised, row-major (nu, n_theta)."""
    structure: PolicyStructure = field(default_factory=AmpcStructure)
    settings: Mapping[str, Any] = field(default_factory=dict)
    """The training settings as trained (see workers.training.TrainingSettings)."""
    metrics: Mapping[str, Any] = field(default_factory=dict)
    """Held-out errors and training counts (see workers.training.train)."""
    validation: Mapping[str, Any] | None = None
    """Closed-loop figures (see workers.training.validation); None: not validated."""
    history: tuple[Mapping[str, Any], ...] = ()
    """One record per epoch and network: network, epoch, train_loss, val_loss."""
    provenance: Provenance | None = None
    """None: not made by a training (a hand-built card)."""

    def __post_init__(self) -> None:
        for name in ("state_names", "input_names", "parameter_names", "parameter_units", "angle_states", "history"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        for name in ("state_units", "input_units"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, tuple(getattr(self, name)))
        nx, nu, nt = len(self.state_names), len(self.input_names), len(self.parameter_names)
        object.__setattr__(self, "theta_nominal", _vector(self.theta_nominal, nt, "theta_nominal"))
        object.__setattr__(self, "theta_bound", _vector(self.theta_bound, nt, "theta_bound"))
        object.__setattr__(self, "u_min", _vector(self.u_min, nu, "u_min"))
        object.__setattr__(self, "u_max", _vector(self.u_max, nu, "u_max"))
        object.__setattr__(self, "control_dt", float(self.control_dt))
        for name, units, n in (
            ("state_units", self.state_units, nx),
            ("input_units", self.input_units, nu),
            ("parameter_units", self.parameter_units, nt),
        ):
            if units is not None and len(units) != n:
                raise InvalidInputError(name, f"needs {n} units, has {len(units)}")
        if not self.control_dt > 0:
            raise InvalidInputError("control_dt", "must be positive")
        if any(not 0 <= i < nx for i in self.angle_states) or len(set(self.angle_states)) != len(self.angle_states):
            raise InvalidInputError("angle_states", f"must be distinct state indices in [0, {nx})")
        nf = len(self.input_features)
        self.normalisation.check(nf, nu, nt)
        self.action_net.check("action_net", nf, nu)
        self.sensitivity_net.check("sensitivity_net", nf, nu * nt)
        self.structure.check(nx, nu)

    @property
    def input_features(self) -> tuple[str, ...]:
        """Names of the networks' inputs (see :func:`feature_names`)."""
        return feature_names(self.state_names, self.angle_states)

    @property
    def nu(self) -> int:
        return len(self.input_names)

    @property
    def n_theta(self) -> int:
        return len(self.parameter_names)

    def to_json(self) -> dict[str, Any]:
        """The card in the layout of :data:`CARD_VERSION` (what model.json holds)."""
        return {
            "format_version": CARD_VERSION,
            "system": self.system,
            "state_names": list(self.state_names),
            "state_units": None if self.state_units is None else list(self.state_units),
            "input_names": list(self.input_names),
            "input_units": None if self.input_units is None else list(self.input_units),
            "parameter_names": list(self.parameter_names),
            "parameter_units": list(self.parameter_units),
            "theta_nominal": self.theta_nominal.tolist(),
            "theta_bound": self.theta_bound.tolist(),
            "u_min": self.u_min.tolist(),
            "u_max": self.u_max.tolist(),
            "control_dt": self.control_dt,
            "angle_states": list(self.angle_states),
            "input_features": list(self.input_features),
            "normalisation": self.normalisation.to_json(),
            "structure": self.structure.to_json(),
            "action_net": self.action_net.to_json(),
            "sensitivity_net": self.sensitivity_net.to_json(),
            "settings": dict(self.settings),
            "metrics": dict(self.metrics),
            "validation": None if self.validation is None else dict(self.validation),
            "history": [dict(h) for h in self.history],
            "provenance": None if self.provenance is None else self.provenance.to_json(),
        }


def _card(doc: Mapping[str, Any], version: int) -> ModelCard:
    norm = doc["normalisation"]
    provenance = doc.get("provenance")
    card = ModelCard(
        system=doc["system"],
        state_names=doc["state_names"],
        state_units=doc.get("state_units"),
        input_names=doc["input_names"],
        input_units=doc.get("input_units"),
        parameter_names=doc["parameter_names"],
        parameter_units=doc["parameter_units"],
        theta_nominal=doc["theta_nominal"],
        theta_bound=doc["theta_bound"],
        u_min=doc["u_min"],
        u_max=doc["u_max"],
        control_dt=doc["control_dt"],
        angle_states=doc["angle_states"],
        normalisation=Normalisation(**{f.name: norm[f.name] for f in fields(Normalisation)}),
        action_net=Network.from_json(doc["action_net"]),
        sensitivity_net=Network.from_json(doc["sensitivity_net"]),
        structure=structure_from_json(doc["structure"]) if version >= 2 else AmpcStructure(),
        settings=doc.get("settings") or {},
        metrics=doc.get("metrics") or {},
        validation=doc.get("validation"),
        history=doc.get("history") or (),
        # version 1 wrote {} for a training without provenance
        provenance=Provenance.from_json(provenance) if provenance else None,
    )
    if version >= 2 and tuple(doc["input_features"]) != card.input_features:
        raise InvalidInputError("input_features", f"{doc['input_features']} do not follow from the angle states")
    return card


def card_from_json(doc: Any, source: str = "<memory>", field: str = "model") -> ModelCard:
    """The card of a parsed model.json of any of :data:`READABLE_VERSIONS`; :class:`ModelError`
    (with ``source`` and the offending field in its reason) for anything else."""
    if not isinstance(doc, Mapping):
        raise ModelError(source, f"model at {source} is not a JSON object", field)
    version = doc.get("format_version")
    if version not in READABLE_VERSIONS:
        readable = ", ".join(map(str, READABLE_VERSIONS))
        raise ModelError(source, f"model at {source} has format version {version!r}; readable: {readable}", field)
    try:
        return _card(doc, version)
    except InvalidInputError as exc:
        raise ModelError(source, f"model at {source}: {exc.field}: {exc.reason}", field) from None
    except KeyError as exc:
        raise ModelError(source, f"model at {source} lacks the field {exc.args[0]!r}", field) from None
    except (AttributeError, TypeError, ValueError, IndexError) as exc:
        raise ModelError(source, f"model at {source} is malformed: {exc}", field) from None


def load_model_card(path: str | Path, system: str | None = None, field: str = "model") -> ModelCard:
    """The card of the model directory ``path`` (or of the model.json it names), checked to be a
    ``system`` model unless None. Every failure is a :class:`ModelError` whose ``field`` is
    ``field``, the input that named the model."""
    file = Path(path)
    if file.is_dir():
        file = file / CARD_FILE
    try:
        text = file.read_text()
    except OSError as exc:
        raise ModelError(str(path), f"cannot read a model at {path}: {exc.strerror or exc}", field) from None
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise ModelError(str(path), f"cannot read a model at {path}: not JSON ({exc})", field) from None
    card = card_from_json(doc, str(path), field)
    if system is not None and card.system != system:
        raise ModelError(str(path), f"{path} is a {card.system} model, not {system}", field)
    return card
