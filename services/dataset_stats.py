"""Histograms of a dataset for people: where the states were sampled and what the solves cost.

Computed from the committed shards' columns only (x0, status, iterations, solve_time_s), so a
dataset of millions of rows is summarised without loading its trajectories or sensitivities.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from dataclasses import asdict, dataclass

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from services.dataset_store import Dataset

COLUMNS = ["x0", "status", "iterations", "solve_time_s"]
CACHE_SIZE = 64
"""Histogram results kept in memory. A committed shard never changes (first commit wins), so
the committed shard files determine the result: the dashboard's polls of a dataset re-read
nothing until a shard commits."""
_cache: OrderedDict[tuple, dict] = OrderedDict()
_cache_lock = threading.Lock()


@dataclass(frozen=True)
class Histogram:
    """Counts of one quantity in equal-width bins."""

    name: str
    """What is counted: a state name, ``iterations`` or ``solve_time_s``."""
    unit: str
    """Unit of the bin edges."""
    edges: list[float]
    """Bin edges: bins + 1 increasing values (a single value repeated when all samples agree)."""
    counts: list[int]
    """Samples per bin: bins values."""


def histogram(name: str, unit: str, values: np.ndarray, bins: int) -> Histogram:
    """Equal-width histogram of the finite entries of ``values``."""
    values = values[np.isfinite(values)]
    if values.size == 0:
        return Histogram(name, unit, [], [])
    lo, hi = float(values.min()), float(values.max())
    if lo == hi:
        return Histogram(name, unit, [lo, hi], [int(values.size)])
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    return Histogram(name, unit, edges.tolist(), counts.astype(int).tolist())


def dataset_histograms(ds: Dataset, bins: int = 20) -> dict:
    """Histograms of the sampled states (every row) and of the solve figures (accepted rows).

    Returns ``{"rows", "accepted", "states": [Histogram], "solve": [Histogram]}`` as JSON-ready
    dicts; an empty dataset gives zero rows and empty lists.
    """
    entries = ds.manifest()
    if not entries:
        return {"rows": 0, "accepted": 0, "states": [], "solve": []}
    key = (str(ds.root), bins, tuple((i, str(ds.shard_path(entries[i]))) for i in sorted(entries)))
    with _cache_lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
    result = _compute(ds, entries, bins)
    with _cache_lock:
        _cache[key] = result
        while len(_cache) > CACHE_SIZE:
            _cache.popitem(last=False)
    return result


def _compute(ds: Dataset, entries: dict, bins: int) -> dict:
    tables = [pq.read_table(ds.shard_path(entries[i]), columns=COLUMNS) for i in sorted(entries)]
    schema = pq.read_schema(ds.shard_path(entries[min(entries)]))
    meta = json.loads(schema.metadata.get(b"paampc", b"{}"))
    x0 = np.concatenate([t.column("x0").combine_chunks().to_numpy_ndarray() for t in tables])
    names, units = meta["state_names"], meta["state_units"]
    states = [histogram(n, u, x0[:, i], bins) for i, (n, u) in enumerate(zip(names, units, strict=True))]
    ok = [t.filter(pc.equal(t.column("status"), "ok")) for t in tables]
    iterations = np.concatenate([t.column("iterations").to_numpy().astype(float) for t in ok])
    solve_time = np.concatenate([t.column("solve_time_s").to_numpy() for t in ok])
    solve = [
        histogram("iterations", "IPOPT iterations", iterations, bins),
        histogram("solve_time_s", "s", solve_time, bins),
    ]
    return {
        "rows": int(x0.shape[0]),
        "accepted": int(iterations.size),
        "states": [asdict(h) for h in states],
        "solve": [asdict(h) for h in solve],
    }
