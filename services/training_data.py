"""Reading what a training fits from the dataset store: the ok rows of one or several datasets'
committed shards, streamed batch by batch into :class:`workers.training.TrainingData`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.dataset as pads

from services.dataset_store import TRAINING_COLUMNS, Dataset, column_matrix
from workers.errors import DatasetError
from workers.training import TrainingData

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
