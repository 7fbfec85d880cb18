"""Model artifacts on disk: one directory per model version.

model.json          description (names, θ_nom, normalisation, weights), metrics, validation,
                    training history, provenance: what workers.policy.AmpcPolicy loads
weights.pt          the PyTorch state dicts of both networks
paampc_policy.h/.c  the dependency-free C99 evaluator (workers.export_c)
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

from services.training import TrainedModel
from workers.errors import DatasetError
from workers.export_c import export_c
from workers.policy import model_file


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def save_model(model: TrainedModel, out_dir: Path, validation: dict | None = None) -> Path:
    """Write every artifact of ``model`` into ``out_dir``; model.json last, so its presence
    means the version is complete."""
    import torch

    out_dir.mkdir(parents=True, exist_ok=True)
    torch.save(model.torch_state, out_dir / "weights.pt")
    export_onnx(model.description, out_dir / "model.onnx")
    header, source = export_c(model.description)
    _atomic_write(out_dir / "paampc_policy.h", header.encode())
    _atomic_write(out_dir / "paampc_policy.c", source.encode())
    doc = {**model.description, "metrics": model.metrics, "validation": validation, "history": model.history}
    _atomic_write(out_dir / "model.json", json.dumps(doc).encode())
    return out_dir / "model.json"


def export_onnx(description: dict, path: Path) -> None:
    """The whole policy (features, normalisation, both networks, adaptation, clipping) in ONNX."""
    import torch

    from services.training import torch_policy

    nx, nt = len(description["state_names"]), len(description["parameter_names"])
    example = (torch.zeros(1, nx, dtype=torch.float64), torch.zeros(1, nt, dtype=torch.float64))
    batch = {0: "batch"}
    tmp = path.with_name(f".{path.name}.tmp")
    # The TorchScript exporter handles this plain graph without onnxscript; its warning that it
    # is the legacy path is not actionable here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            torch_policy(description),
            example,
            str(tmp),
            input_names=["state", "theta"],
            output_names=["u"],
            dynamic_axes={"state": batch, "theta": batch, "u": batch},
            dynamo=False,
        )
    os.replace(tmp, path)


def load_model_description(path: Path) -> dict:
    """The description in a model directory (or a model.json path)."""
    file = model_file(path)
    if not file.exists():
        raise DatasetError(str(path), "has no model.json")
    return json.loads(file.read_text())
