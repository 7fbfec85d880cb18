"""Peak memory of training on a wheelbot-shaped dataset: load (scan) + one epoch of both networks.

Writes a synthetic dataset with the real sample-row schema of the wheelbot (every column at its
real size, trajectories and sensitivities included, committed shard by shard through the store),
then, in a fresh process per size, loads the first k shards (a manifest of k entries over the
same files) with :func:`services.training_data.load_training_data` and trains one epoch of each
network with the mirror images on. Each child reports its peak RSS (``ru_maxrss``); the slope
per million rows is fitted over the sizes and extrapolated to the paper's 3.5 M rows.

    nice -n 10 .venv/bin/python bench/training_memory.py --rows 1000000 --dir /tmp/paampc-mem

The labels are random: the figures are memory, not accuracy. The networks are small (one epoch
of the paper's 100-wide nets over 4 M virtual rows would take an hour on two cores); their
weights are kilobytes either way.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from services.dataset_store import Dataset
from workers.job import JobSpec
from workers.shard import arrow_schema, cached_ocp

SYSTEM = "wheelbot"


def _flat(values: np.ndarray, typ: pa.DataType) -> pa.Array:
    storage = pa.FixedSizeListArray.from_arrays(pa.array(values.ravel()), values[0].size)
    return pa.ExtensionArray.from_storage(typ, storage) if isinstance(typ, pa.ExtensionType) else storage


def write_dataset(root: Path, rows: int, shard_rows: int) -> float:
    """A committed dataset of ``rows`` ok rows in shards of ``shard_rows``; returns seconds taken."""
    t0 = time.perf_counter()
    spec = JobSpec(SYSTEM, rows, shard_size=shard_rows, seed=0, check_fraction=0.0)
    ds = Dataset(root)
    ds.create_or_verify("mem", spec)
    ocp = cached_ocp(SYSTEM)
    schema = arrow_schema(ocp, spec.shard("mem", 0))
    rng = np.random.default_rng(0)
    region = ocp.system.default_region
    # the trajectories are never read by training: one random block serves every shard (files
    # keep their real size; generating 16 GB of random numbers would dominate the writing time)
    big = {
        name: _flat(rng.normal(size=(shard_rows, int(np.prod(schema.field(name).type.shape)))), schema.field(name).type)
        for name in ("u_opt", "x_opt", "du_dtheta")
    }
    for i in range(spec.n_shards):
        n = min(shard_rows, rows - i * shard_rows)
        cols: dict[str, pa.Array] = {
            "job_id": pa.array(["mem"] * n),
            "shard_index": pa.array(np.full(n, i, np.int32)),
            "sample_index": pa.array(np.arange(i * shard_rows, i * shard_rows + n)),
            "seed": pa.array(np.zeros(n, np.int64)),
            "x0": _flat(rng.uniform(region.lower, region.upper, (n, ocp.system.nx)), schema.field("x0").type),
            "status": pa.array(["ok"] * n),
            "ipopt_status": pa.array(["Solve_Succeeded"] * n),
            "fd_checked": pa.array(np.zeros(n, bool)),
            "error": pa.nulls(n, pa.string()),
        }
        for name in ("u0", "du0_dtheta", "du0_dx0"):
            cols[name] = _flat(rng.normal(size=(n, schema.field(name).type.list_size)), schema.field(name).type)
        for name, arr in big.items():
            cols[name] = arr.slice(0, n)
        for field in schema:
            if field.name not in cols:
                cols[field.name] = pa.array(np.zeros(n), pa.float64()).cast(field.type)
        table = pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)
        ds.commit_shard(i, table, {"n_rows": n})
    return time.perf_counter() - t0


def subset(root: Path, k: int, into: Path) -> Path:
    """A dataset over the first k committed shards of ``root`` (its files, a manifest of k)."""
    shutil.rmtree(into, ignore_errors=True)
    (into / "_manifest").mkdir(parents=True)
    shutil.copy(root / "dataset.json", into / "dataset.json")
    (into / "shards").symlink_to(root / "shards")
    for i in sorted(Dataset(root).manifest())[:k]:
        name = f"shard-{i:06d}.json"
        shutil.copy(root / "_manifest" / name, into / "_manifest" / name)
    return into


def measure(path: Path) -> dict:
    """In this process: peak RSS after imports, after loading, after one epoch of both nets."""
    from services.training_data import load_training_data
    from workers.training import TrainingSettings, train

    def peak_mb() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux

    base = peak_mb()
    t0 = time.perf_counter()
    data = load_training_data(path)
    load_s, loaded = time.perf_counter() - t0, peak_mb()
    nets = TrainingSettings(action_hidden=[32, 32], sensitivity_hidden=[32, 32], epochs=1, patience=1, batch_size=4096)
    t0 = time.perf_counter()
    model = train(data, nets)
    return {
        "rows": len(data.states),
        "rows_augmented": model.card.metrics["n_train_augmented"],
        "rss_imports_mb": base,
        "rss_loaded_mb": loaded,
        "rss_peak_mb": peak_mb(),
        "load_s": load_s,
        "train_s": time.perf_counter() - t0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--shard-rows", type=int, default=5000)
    parser.add_argument("--dir", type=Path, default=Path("/tmp/paampc-training-memory"))
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    parser.add_argument("--measure", type=Path, help=argparse.SUPPRESS)  # the child's entry
    args = parser.parse_args()
    if args.measure:
        print(json.dumps(measure(args.measure)))
        return
    root = args.dir / "full"
    if not (root / "dataset.json").exists() or sum(e.n_rows for e in Dataset(root).manifest().values()) != args.rows:
        shutil.rmtree(root, ignore_errors=True)
        took = write_dataset(root, args.rows, args.shard_rows)
        size = sum(p.stat().st_size for p in (root / "shards").iterdir())
        print(f"wrote {args.rows} rows ({size / 1e9:.1f} GB, {size / args.rows / 1e3:.1f} kB per row) in {took:.0f} s")
    n_shards = len(Dataset(root).manifest())
    results = []
    for frac in args.fractions:
        k = max(1, round(frac * n_shards))
        path = root if k == n_shards else subset(root, k, args.dir / f"first-{k}")
        out = subprocess.run(
            [sys.executable, __file__, "--measure", str(path)], check=True, capture_output=True, text=True
        )
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
        r = results[-1]
        print(
            f"{r['rows']:>9} rows ({r['rows_augmented']} with images): RSS after imports {r['rss_imports_mb']:.0f} MB, "
            f"loaded {r['rss_loaded_mb']:.0f} MB, peak of one epoch {r['rss_peak_mb']:.0f} MB "
            f"(load {r['load_s']:.1f} s, epoch {r['train_s']:.0f} s)"
        )
    rows = np.array([r["rows"] for r in results], dtype=float) / 1e6
    peak = np.array([r["rss_peak_mb"] for r in results])
    slope, intercept = np.polyfit(rows, peak, 1) if len(rows) > 1 else (peak[0] / rows[0], 0.0)
    at = slope * 3.5 + intercept
    print(f"slope {slope:.0f} MB per million rows, intercept {intercept:.0f} MB")
    print(f"extrapolated peak at 3.5 M rows: {at:.0f} MB ({at / 4096:.2f} of the 4 GB target)")
    largest = results[-1]
    naive = largest["rows"] * 2093 * 8 / 2**20  # every column of every row, as the loader once read it
    print(
        f"ratios at {largest['rows']} rows: peak / naive full-table read {largest['rss_peak_mb'] / naive:.3f}, "
        f"loaded / peak {largest['rss_loaded_mb'] / largest['rss_peak_mb']:.2f}"
    )


if __name__ == "__main__":
    main()
