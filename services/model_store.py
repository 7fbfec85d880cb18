"""Model artifacts on disk: one directory per model version, and the one way a version is made
(:func:`train_validate_save`, used by ``paampc train`` and the training service).

model.json          the model card (workers.model_card): names, θ_nom, normalisation, weights,
                    structure, metrics, validation, training history, provenance
weights.pt          the PyTorch state dicts of both networks
model.onnx          the whole policy in ONNX
paampc_policy.h/.c  the dependency-free C99 evaluator (workers.export_c)
"""

from __future__ import annotations

import io
import json
import subprocess
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from services.files import space_checked, write_atomic
from workers.export_c import export_c
from workers.model_card import CARD_FILE, ModelCard, Provenance, load_model_card
from workers.training import TrainingData, TrainingSettings, train, validate_closed_loop
from workers.training.networks import torch_policy

ARTIFACT_FILES = ("weights.pt", "model.onnx", "paampc_policy.h", "paampc_policy.c")
"""What :func:`save_model` writes before the card."""


def save_model(card: ModelCard, torch_state: dict, out_dir: Path) -> Path:
    """Write every artifact of a model into ``out_dir``; model.json last, so its presence means
    the version is complete (every artifact is durable before it is written). Returns the path
    of model.json.

    Each artifact is made in memory and written as bytes, so a full filesystem is always
    :class:`workers.errors.StoreFullError` (``torch.save`` to a full disk raises a bare
    RuntimeError); a save that fails removes what it wrote, unless a card was there before (an
    earlier complete version of the same directory is never taken apart)."""
    import torch

    had_card = (out_dir / CARD_FILE).exists()
    try:
        with space_checked(out_dir):
            out_dir.mkdir(parents=True, exist_ok=True)
        weights = io.BytesIO()
        torch.save(torch_state, weights)
        write_atomic(out_dir / "weights.pt", weights.getvalue())
        export_onnx(card, out_dir / "model.onnx")
        header, source = export_c(card)
        write_atomic(out_dir / "paampc_policy.h", header.encode())
        write_atomic(out_dir / "paampc_policy.c", source.encode())
        write_atomic(out_dir / CARD_FILE, json.dumps(card.to_json()).encode())
    except BaseException:
        if not had_card and not (out_dir / CARD_FILE).exists():
            for name in ARTIFACT_FILES:
                (out_dir / name).unlink(missing_ok=True)
        raise
    return out_dir / CARD_FILE


def export_onnx(card: ModelCard, path: Path) -> None:
    """The whole policy (features, normalisation, both networks, adaptation and the card's structure
    around them: clips, feedback, cut-off) in ONNX, evaluated as :func:`workers.training.networks.torch_policy`."""
    import torch

    nx, nt = len(card.state_names), card.n_theta
    example = (torch.zeros(1, nx, dtype=torch.float64), torch.zeros(1, nt, dtype=torch.float64))
    batch = {0: "batch"}

    buffer = io.BytesIO()
    # The TorchScript exporter handles this plain graph without onnxscript; its warning that
    # it is the legacy path is not actionable here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            torch_policy(card),
            example,
            buffer,
            input_names=["state", "theta"],
            output_names=["u"],
            dynamic_axes={"state": batch, "theta": batch, "u": batch},
            dynamo=False,
        )
    write_atomic(path, buffer.getvalue())


def load_model_description(path: Path) -> dict:
    """The card of a model directory as JSON (the layout of the current format version), for
    the HTTP view of a model."""
    return load_model_card(path).to_json()


def _git_commit() -> str | None:
    """The commit of this code, None outside a git checkout (an installed image)."""
    try:
        res = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True
        )
    except OSError:
        return None
    commit = res.stdout.strip()
    return commit if res.returncode == 0 and commit else None


def train_validate_save(
    data: TrainingData,
    settings: TrainingSettings,
    out_dir: Path,
    on_epoch: Callable[[dict], None] | None = None,
    init_model: Path | None = None,
) -> tuple[ModelCard, Path]:
    """Make one model version from ``data``: train with ``settings`` (see :func:`workers.training.train`;
    ``init_model``: the model.json of a model to start from), validate in closed loop
    (``validation_instances`` 0 skips it), write the artifacts. Returns the saved card and the path
    of its model.json."""
    provenance = Provenance(
        datasets=tuple(data.metadata["datasets"]),
        dataset_rows=data.n_rows_total,
        ok_rows=len(data.states),
        seed=settings.seed,
        code_version=data.metadata.get("code_version"),
        git_commit=_git_commit(),
        init_model=None if init_model is None else str(init_model),
    )
    init = None if init_model is None else load_model_card(init_model, field="init_model")
    model = train(data, settings, on_epoch=on_epoch, provenance=provenance, init=init)
    card = model.card
    if settings.validation_instances > 0:
        card = replace(card, validation=validate_closed_loop(card, settings.validation()))
    return card, save_model(card, model.torch_state, out_dir)
