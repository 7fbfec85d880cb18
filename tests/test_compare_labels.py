"""scripts/compare-labels.py on two real datasets of the same states labelled by two solvers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from services.dataset_store import Dataset
from workers.job import JobSpec
from workers.shard import run_shard

ROOT = Path(__file__).resolve().parents[1]


def _dataset(root: Path, seed: int, **options: object) -> Path:
    """Four uniform cartpole states (fixed by the seed alone), labelled with ``options``."""
    spec = JobSpec("cartpole", 4, shard_size=4, seed=seed, check_fraction=0.0, solver_options=options)
    Dataset(root).create_or_verify(root.name, spec)
    table, summary = run_shard(spec.shard(root.name, 0))
    Dataset(root).commit_shard(0, table, summary.to_json())
    return root


def _compare(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "compare-labels.py"), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_two_solvers_labels_of_the_same_states_are_compared_and_other_states_refused(tmp_path):
    ipopt = _dataset(tmp_path / "ipopt", 4, solver="ipopt", compiled=False)
    fatrop = _dataset(tmp_path / "fatrop", 4, solver="fatrop", compiled=False)
    done = _compare(ipopt, fatrop, "--json", tmp_path / "out.json", "--block", 2)
    assert done.returncode == 0, done.stderr
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["same_states"] == 4 and out["a"]["solvers"] == {"ipopt": 4}
    assert set(out["b"]["solvers"]) <= {"fatrop", "ipopt"} and out["b"]["solvers"].get("fatrop", 0) >= 1
    cost = out["cost_b_vs_a"]
    assert cost["same"] + cost["lower"] + cost["higher"] == out["ok_in_both"] >= 1
    assert cost["mean_rel_low"] <= cost["mean_rel"] <= cost["mean_rel_high"]
    assert "4 states in both" in done.stdout
    # another seed draws other states: not comparable, exit 2
    other = _dataset(tmp_path / "other", 5, solver="ipopt", compiled=False)
    refused = _compare(ipopt, other)
    assert refused.returncode == 2 and "do not label the same states" in refused.stderr
    assert _compare(ipopt, tmp_path).returncode == 2  # not a dataset
