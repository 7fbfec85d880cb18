"""The command line: a good solve prints JSON; bad arguments exit 2 with a clear message."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def paampc(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "api.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def test_solve_json_reports_inputs_sensitivities_and_check():
    res = paampc("solve", "--system", "cartpole", "--x0", "0.1,0.3,0,0", "--theta", "M=0.8", "--check", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["status"] == "ok" and out["theta"]["M"] == 0.8
    assert len(out["u_opt"]) == 40 and len(out["du_dtheta"][0][0]) == 5
    assert out["fd_checked"] and out["fd_max_rel_error"] < 1e-3
    assert out["kkt_residual"] < 1e-4 and out["licq"] and out["strict_complementarity"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["solve", "--x0", "0,1"], "--x0: needs 4 values"),
        (["solve", "--x0", "0,a,0,0"], "comma-separated numbers"),
        (["solve", "--x0", "0,1,0,0", "--theta", "Q=1"], "theta.Q: unknown parameter"),
        (["solve", "--x0", "0,1,0,0", "--theta", "M"], "NAME=VALUE"),
        (["solve", "--system", "segway", "--x0", "0,1,0,0"], "invalid choice: 'segway'"),
        (["synth", "--samples", "0", "--out", "x"], "positive integer"),
        (["synth", "--samples", "10", "--out", "x", "--check-fraction", "2"], "[0, 1]"),
        (["synth", "--samples", "10", "--out", "x", "--region-lower", "0,0,0,0"], "go together"),
        (
            ["synth", "--samples", "10", "--out", "x", "--region-lower=1,-1,-1,-1", "--region-upper=-1,1,1,1"],
            "region.x: lower 1.0 must be below upper -1.0",
        ),
        (["synth", "--samples", "10"], "--out"),
        (["synth", "--samples", "2", "--out", "x", "--sampling", "policy"], "policy_model: is given exactly"),
        (
            ["synth", "--samples", "2", "--out", "x", "--sampling", "policy", "--policy-model", "/nowhere"],
            "cannot read",
        ),
        (["synth", "--samples", "2", "--out", "x", "--rollout-steps", "0"], "positive integer"),
    ],
)
def test_bad_arguments_exit_2_with_reason(args, message, tmp_path):
    res = paampc(*args)
    assert res.returncode == 2
    assert message in res.stderr
    assert not (tmp_path / "x").exists()


def test_existing_dataset_with_other_arguments_is_refused(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "dataset.json").write_text(json.dumps({"samples": 5}))
    res = paampc("synth", "--samples", "4", "--shard-size", "2", "--out", str(out), "--workers", "1")
    assert res.returncode == 1
    assert "different specification" in res.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "--dataset", "nowhere", "--out", "m"], "no finished shard"),
        (["train", "--dataset", "d", "--out", "m", "--action-hidden", "64,0"], "layer widths must be positive"),
        (["train", "--dataset", "d", "--out", "m", "--activation", "sigmoid"], "invalid choice"),
    ],
)
def test_bad_train_arguments(args, message):
    res = paampc(*args)
    assert res.returncode in (1, 2) and message in res.stderr


def test_train_writes_a_model_directory(tmp_path):
    from services.dataset_store import Dataset
    from workers.shard import ShardSpec, run_shard

    ds = Dataset(tmp_path / "ds")
    ds.create_or_verify({"samples": 16})
    table, summary = run_shard(ShardSpec("cli", 0, 0, 16, seed=4, check_fraction=0.0))
    ds.commit_shard(0, table, summary.to_json())
    res = paampc(
        "train",
        "--dataset",
        str(tmp_path / "ds"),
        "--out",
        str(tmp_path / "m"),
        "--epochs",
        "5",
        "--action-hidden",
        "8",
        "--sensitivity-hidden",
        "8",
        "--batch-size",
        "4",
        "--patience",
        "3",
        "--instances",
        "1",
    )
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout[res.stdout.index("{") :])
    assert report["metrics"]["n_train"] >= 9 and "instances_theta_true" in report["validation"]
    model = json.loads((tmp_path / "m" / "model.json").read_text())
    assert model["provenance"]["datasets"] == [str((tmp_path / "ds").resolve())]
    assert model["settings"]["batch_size"] == 4 and model["settings"]["patience"] == 3
