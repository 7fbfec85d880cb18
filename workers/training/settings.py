"""What decides one training run and its closed-loop validation: :class:`TrainingSettings`, the
one declaration the REST request (``api.schemas.TrainingCreate``), ``paampc train``'s options and
the stored training record are made from."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from workers.errors import InvalidInputError
from workers.settings import INT32_MAX, Bounded, JsonInt, Settings
from workers.systems import System
from workers.systems.defaults import NetworkSettings
from workers.training.validation import ValidationSettings

Activation = Literal["tanh", "relu", "gelu", "relu-tanh"]
"""A network's activation (see :data:`workers.model_card.ACTIVATIONS`)."""
LayerWidth = Bounded(1, 4096)
LayerWidths = list[LayerWidth] | None


class TrainingSettings(Settings):
    """Everything that decides a training run and its validation. The network fields left unset
    (None) take the system's (:attr:`System.networks`, see :meth:`for_system`): a stored training
    says exactly what was trained."""

    seed: JsonInt = Field(0, ge=0, le=INT32_MAX)
    """Seed of the split, the images' redraws, the networks' initialisation and the batches."""
    epochs: JsonInt = Field(400, ge=1, le=100_000)
    """Upper bound on epochs per network (early stopping)."""
    batch_size: JsonInt = Field(512, ge=1, le=1_000_000)
    """Samples per gradient step; small datasets want 32-64."""
    patience: JsonInt = Field(40, ge=1, le=10_000)
    """Early stopping: epochs without a better validation loss."""
    val_fraction: float = Field(0.1, gt=0.0, lt=0.5)
    """Held-out share (by sample, after a seeded shuffle)."""
    loss: Literal["l1.5", "mse"] = "l1.5"
    """l1.5: mean|e|^1.5 + 0.1 mean|e| on normalised targets (robust to the kinks of u*); or mse."""
    sensitivity_clip: float = Field(2.0, gt=0.0, le=1e3)
    """Normalised sensitivity targets are clipped to ±this (outliers at active-set changes)."""
    weight_decay: float = Field(1e-4, ge=0.0, le=1.0)
    """AdamW's weight decay of both networks."""
    activation: Activation | None = None
    """Both networks' activation (relu-tanh: the paper's mix, ReLU then tanh); None: the system's."""
    action_hidden: LayerWidths = Field(None, min_length=1, max_length=32)
    """Widths of Ũ's hidden layers, e.g. 64,64,64,64; None: the system's."""
    sensitivity_hidden: LayerWidths = Field(None, min_length=1, max_length=32)
    """Widths of G̃'s hidden layers; None: the system's."""
    action_lr: float | None = Field(None, gt=0, lt=1)
    """Ũ's AdamW learning rate (cosine-decayed to 5 % over the epochs); None: the system's."""
    sensitivity_lr: float | None = Field(None, gt=0, lt=1)
    """G̃'s learning rate; None: the system's."""
    linear_skip: bool | None = None
    """A linear map of the state added to both networks' outputs (zero at the start); None: the system's."""
    structure: Literal["system", "ampc"] = "system"
    """The structure around the networks: ``system`` the system's own controller
    (:attr:`System.policy_structure` at :attr:`System.policy_dt`; the wheelbot's deployed LQR plus the
    networks' residual clipped to 0.1 N m, every 6 ms) or ``ampc`` the plain AMPC at the OCP's dt."""
    sobolev_weight: float = Field(0.0, ge=0.0, le=1e3)
    """Weight of fitting Ũ's Jacobian ∂Ũ/∂x (autograd through the features) to the stored ∂u*_0/∂x0
    (plus the feedback's K around an ``lqr_residual``), in Ũ's output scale per training spread of
    each state (the value loss's units): Sobolev training. 0: off; needs datasets with du0_dx0."""
    sensitivity_smoothness: float = Field(0.0, ge=0.0, le=1e3)
    """Weight of a penalty on ∂(G̃Δθ)/∂s, the slope of G̃'s correction in the state, for a Δθ drawn
    uniformly in the parameter bounds per batch (in Ũ's units, like the Sobolev term), towards 0:
    told a θ far from θ_nom that slope adds to the feedback gain, and no label constrains it. 0: off."""
    augment: bool = True
    """Add the mirror images of the training samples under the system's symmetries
    (:attr:`System.symmetries`; exact labels, free states redrawn). No effect without any."""
    validation_instances: JsonInt = Field(20, ge=0, le=1000)
    """Random plant instances of the closed-loop validation, told θ_nom and their true θ; 0: no validation."""
    validation_states: JsonInt = Field(10, ge=0, le=1000)
    """Random initial states (besides the task's start) of the validation on the nominal plant."""

    def for_system(self, system: System) -> TrainingSettings:
        """These settings with every unset network field filled from ``system``'s defaults."""
        action, sens = system.networks.action, system.networks.sensitivity
        filled = {
            "activation": action.activation,
            "action_hidden": list(action.hidden),
            "sensitivity_hidden": list(sens.hidden),
            "action_lr": action.lr,
            "sensitivity_lr": sens.lr,
            "linear_skip": action.skip,
        }
        return self.model_copy(update={k: v for k, v in filled.items() if getattr(self, k) is None})

    @property
    def action_network(self) -> NetworkSettings:
        """Ũ(s) ≈ u*_0(s; θ_nom), of settings filled by :meth:`for_system`."""
        return self._network(self.action_hidden, self.action_lr)

    @property
    def sensitivity_network(self) -> NetworkSettings:
        """G̃(s) ≈ ∂u*_0/∂θ(s; θ_nom), of settings filled by :meth:`for_system`."""
        return self._network(self.sensitivity_hidden, self.sensitivity_lr)

    def _network(self, hidden: list[int] | None, lr: float | None) -> NetworkSettings:
        if hidden is None or lr is None or self.activation is None or self.linear_skip is None:
            raise InvalidInputError("settings", "network fields are unset: fill them with for_system(system) first")
        return NetworkSettings(tuple(hidden), self.activation, lr, self.linear_skip)

    def validation(self) -> ValidationSettings:
        """The closed-loop validation these settings ask for."""
        return ValidationSettings(self.validation_instances, self.validation_states, seed=self.seed)
