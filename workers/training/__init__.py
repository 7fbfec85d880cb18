"""Training the two networks of π(s, θ) = Ũ(s) + G̃(s)(θ − θ_nom) and validating them in closed
loop: the numerics, with no files or records (the services floor reads the datasets and stores
the models).

settings      :class:`TrainingSettings`, the one declaration of a training's options
samples       the ok rows (:class:`TrainingData`) and their mirror images, built on demand
structure     what Ũ learns inside the policy structure, the card around the networks
networks      the MLPs, losses and features in torch; π(s, θ) in torch from a card
fit           one network's fit, the loss terms on its slope in the state
train         :func:`train`: split, label, normalise, fit Ũ and G̃, the card
metrics       held-out errors
validation    the closed-loop validation on the system's task
"""

from workers.training.samples import MirroredSamples, TrainingData
from workers.training.settings import TrainingSettings
from workers.training.train import TrainedModel, train
from workers.training.validation import ValidationSettings, validate_closed_loop

__all__ = [
    "MirroredSamples",
    "TrainedModel",
    "TrainingData",
    "TrainingSettings",
    "ValidationSettings",
    "train",
    "validate_closed_loop",
]
