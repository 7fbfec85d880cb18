"""Two datasets' labels of the same states side by side: jobs that differ only in how they solve
(``options``, e.g. ``--solver ipopt`` against ``fatrop``) and whose states do not depend on the
labels (DAgger along the task: a trained policy drives every run, so each row is the same state
in both). Per dataset: statuses, the solver that found each row, the FD checks, CPU seconds per
ok row from the shard records; then, on the rows ok in both, the costs (same / lower / higher
at 1e-6 relative, the mean and its relative difference with a 95 % bootstrap interval over blocks
of consecutive rows, since the rows of one run are not independent; the median relative
difference) and how far apart the inputs u*_0 are.

    .venv/bin/python scripts/compare-labels.py DATASET_A DATASET_B [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.dataset_store import Dataset, column_matrix


def _rows(values: list) -> np.ndarray:
    """(n, k) from a list column whose failed rows are null (NaN there)."""
    k = len(next(v for v in values if v is not None))
    return np.array([v if v is not None else [np.nan] * k for v in values], dtype=float)


def summary(root: Path) -> tuple[dict[str, object], dict[str, np.ndarray]]:
    """A dataset's figures and its rows (sample index, x0, cost, u0, status), sorted by index."""
    dataset = Dataset(root)
    manifest = dataset.manifest()
    table = dataset.read_table().sort_by("sample_index")
    rows = {
        "index": table.column("sample_index").to_numpy(),
        "x0": column_matrix(table.column("x0")),
        "cost": np.array(table.column("cost").to_pylist(), dtype=float),
        "u0": _rows(table.column("u0").to_pylist()),
        "status": np.array(table.column("status").to_pylist()),
    }
    records = [entry.summary for entry in manifest.values()]
    ok = int((rows["status"] == "ok").sum())
    cpu = sum(float(r["compute_time_s"]) for r in records)
    figures = {
        "rows": len(rows["index"]),
        "statuses": dict(Counter(rows["status"].tolist())),
        "solvers": dict(Counter(table.column("solver").to_pylist())),
        "fd_checked": sum(int(r["fd_checked"]) for r in records),
        "fd_passed": sum(int(r["fd_passed"]) for r in records),
        "compute_s": cpu,
        "solve_s": sum(float(r["solve_time_s"]) for r in records),
        "ok_per_core_hour": ok / cpu * 3600 if cpu else float("nan"),
    }
    return figures, rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs=2, type=Path, metavar="DATASET")
    ap.add_argument("--block", type=int, default=120, help="rows per bootstrap block (a run's OCP intervals)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args()
    for root in args.datasets:
        if not (root / "dataset.json").is_file():
            ap.error(f"{root} is not a dataset (no dataset.json)")
    (fa, ra), (fb, rb) = (summary(root) for root in args.datasets)
    common, ia, ib = np.intersect1d(ra["index"], rb["index"], return_indices=True)
    same_state = np.all(np.abs(ra["x0"][ia] - rb["x0"][ib]) <= 1e-12, axis=1)
    if not same_state.all():
        first = int(common[np.argmin(same_state)])
        print(f"the states differ from sample {first} on: these jobs do not label the same states", file=sys.stderr)
        return 2
    both = (ra["status"][ia] == "ok") & (rb["status"][ib] == "ok")
    ca, cb = ra["cost"][ia][both], rb["cost"][ib][both]
    rel = (cb - ca) / np.maximum(1e-12, np.abs(ca))
    du = np.abs(rb["u0"][ib][both] - ra["u0"][ia][both]).max(axis=1)
    rng = np.random.default_rng(0)
    blocks = np.array_split(np.arange(len(ca)), max(1, len(ca) // max(1, args.block)))
    drawn = [np.concatenate([blocks[j] for j in rng.integers(0, len(blocks), len(blocks))]) for _ in range(2000)]
    ratios = [cb[b].sum() / ca[b].sum() - 1 for b in drawn]
    out = {
        "a": {"path": str(args.datasets[0]), **fa},
        "b": {"path": str(args.datasets[1]), **fb},
        "same_states": len(common),
        "ok_in_both": int(both.sum()),
        "cost_b_vs_a": {
            "same": int((np.abs(rel) <= 1e-6).sum()),
            "lower": int((rel < -1e-6).sum()),
            "higher": int((rel > 1e-6).sum()),
            "mean_a": float(ca.mean()),
            "mean_b": float(cb.mean()),
            "mean_rel": float(cb.sum() / ca.sum() - 1),
            "mean_rel_low": float(np.quantile(ratios, 0.025)),
            "mean_rel_high": float(np.quantile(ratios, 0.975)),
            "median_rel": float(np.median(rel)),
        },
        "u0_max_abs_difference": {"median": float(np.median(du)), "p95": float(np.quantile(du, 0.95))},
    }
    for key in ("a", "b"):
        f = out[key]
        print(
            f"{f['path']}: {f['rows']} rows {f['statuses']}, found by {f['solvers']}; FD {f['fd_passed']}/"
            f"{f['fd_checked']}; {f['compute_s']:.0f} CPU s ({f['solve_s']:.0f} in solves), "
            f"{f['ok_per_core_hour']:,.0f} ok per core-hour"
        )
    c = out["cost_b_vs_a"]
    print(
        f"{len(common)} states in both, {out['ok_in_both']} ok in both; B's cost against A's: same {c['same']}, "
        f"lower {c['lower']}, higher {c['higher']}; mean {c['mean_a']:.6g} → {c['mean_b']:.6g} "
        f"({c['mean_rel']:+.3%} [{c['mean_rel_low']:+.3%}, {c['mean_rel_high']:+.3%}]), "
        f"median relative {c['median_rel']:+.2e}; "
        f"|Δu*_0| median {out['u0_max_abs_difference']['median']:.2e}, p95 {out['u0_max_abs_difference']['p95']:.2e}"
    )
    print(f"ok rows per core-hour, B / A: {fb['ok_per_core_hour'] / fa['ok_per_core_hour']:.2f}×")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
