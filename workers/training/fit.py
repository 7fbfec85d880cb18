"""Fitting one network: AdamW with a cosine schedule and early stopping (:func:`fit_network`), and
the loss terms on a network's slope in the state (:class:`StateSlopes`): Ũ's Sobolev term and the
smoothness of G̃'s correction."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from workers.model_card import Normalisation
from workers.systems.defaults import NetworkSettings
from workers.training.networks import loss_function, mlp, torch_features
from workers.training.settings import TrainingSettings

Batch = Callable[[np.ndarray], tuple[np.ndarray, ...]]
"""Row indices (m,) → (normalised inputs (m, n_in), targets (m, n_out), *the slope term's arguments)."""


def fit_network(
    net: NetworkSettings,
    n_train: int,
    batch: Batch,
    x_va: np.ndarray,
    y_va: np.ndarray,
    st: TrainingSettings,
    name: str,
    on_epoch: Callable[[dict], None] | None,
    slope: Callable[..., Any] | None = None,
    slope_va: tuple[np.ndarray, ...] = (),
    slope_weight: float = 0.0,
    init: Any = None,
):
    """AdamW with a cosine schedule and early stopping over ``n_train`` rows whose (inputs,
    targets, *extra) ``batch`` builds from row indices; returns (best model, history).
    ``slope(model, *extra)``: a loss term on the network's slope in the state (Ũ's Sobolev term,
    G̃'s smoothness) added with ``slope_weight`` (and on the validation rows, with ``slope_va``),
    so that early stopping sees it too. ``init``: a network of the same shape to start from (a
    warm start) instead of a fresh one."""
    import torch

    model = init if init is not None else mlp(x_va.shape[1], y_va.shape[1], net)
    opt = torch.optim.AdamW(model.parameters(), lr=net.lr, weight_decay=st.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=st.epochs, eta_min=0.05 * net.lr)
    loss_fn = loss_function(st.loss)
    xv, yv = torch.from_numpy(x_va), torch.from_numpy(y_va)
    gen = torch.Generator().manual_seed(st.seed)

    def held_out_loss() -> float:
        model.eval()
        with torch.no_grad():
            val = float(loss_fn(model(xv), yv))
        if slope is not None:  # needs autograd through the inputs, so outside no_grad
            val += slope_weight * float(slope(model, *slope_va).detach())
        return val

    def weights() -> dict:
        return {k: v.clone() for k, v in model.state_dict().items()}

    best, best_state, stale, history = math.inf, None, 0, []
    if init is not None:  # where a warm start begins is a candidate too: it never ends worse on the held-out rows
        best, best_state = held_out_loss(), weights()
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
        val = held_out_loss()
        record = {"network": name, "epoch": epoch, "train_loss": total / n_train, "val_loss": val}
        history.append(record)
        if on_epoch:
            on_epoch(record)
        if val < best - 1e-9:
            best, stale, best_state = val, 0, weights()
        else:
            stale += 1
            if stale >= st.patience:
                break
    model.load_state_dict(best_state)
    return model, history


class StateSlopes:
    """Loss terms on a network's Jacobian in the state, in the units the networks see: output per
    Ũ's scale, state per its training spread (the slope's share of Ũ's range across one spread of
    the state), the value loss's units.

    angles: the angle states (two features each); norm: the training's normalisation;
    j_scale (nu, nx): the Jacobians' scale; nu, n_theta: the sizes."""

    def __init__(
        self, angles: list[int], norm: Normalisation, j_scale: np.ndarray, loss: str, nu: int, n_theta: int
    ) -> None:
        import torch

        self.angles, self.nu, self.n_theta = angles, nu, n_theta
        self.in_mean, self.in_scale = torch.from_numpy(norm.input_mean), torch.from_numpy(norm.input_scale)
        self.u_scale = torch.from_numpy(np.asarray(norm.u_scale, float))
        self.g_scale = torch.from_numpy(np.asarray(norm.g_scale, float))
        self.j_scale = torch.from_numpy(j_scale)
        self.loss = loss_function(loss)

    def _jacobian(self, y, xs):
        """∂y/∂x (B, nu, nx) of outputs y (B, nu) built from states xs, kept differentiable."""
        import torch

        rows = [torch.autograd.grad(y[:, j].sum(), xs, create_graph=True)[0] for j in range(self.nu)]
        return torch.stack(rows, dim=1)

    def _outputs(self, model, states: np.ndarray):
        import torch

        xs = torch.from_numpy(states).requires_grad_(True)
        return xs, model(torch_features(xs, self.angles, self.in_mean, self.in_scale))

    def sobolev(self, model, states: np.ndarray, target: np.ndarray):
        """Ũ's Jacobian at states (B, nx) against ``target`` (B, nu, nx), already divided by j_scale."""
        import torch

        xs, y = self._outputs(model, states)
        jac = self._jacobian(y, xs) * self.u_scale[None, :, None]
        return self.loss(jac / self.j_scale, torch.from_numpy(target))

    def smoothness(self, model, states: np.ndarray, dtheta: np.ndarray):
        """The slope of G̃'s correction G̃(s)Δθ (input units) at states (B, nx), for Δθ (B, n_theta), towards 0."""
        import torch

        xs, y = self._outputs(model, states)
        g = (y * self.g_scale).reshape(-1, self.nu, self.n_theta)
        correction = (g * torch.from_numpy(dtheta)[:, None, :]).sum(dim=2)  # G̃Δθ, input units
        jac = self._jacobian(correction, xs)
        return self.loss(jac / self.j_scale, torch.zeros_like(jac))
