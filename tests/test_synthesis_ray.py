"""Synthesis on a real local Ray instance, and the CLI killed with SIGKILL and resumed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.compute as pc
import pytest

from services.dataset_store import Dataset
from services.synthesis import run_synthesis
from workers.job import JobSpec

PAAMPC = [sys.executable, "-m", "api.cli"]
ROOT = Path(__file__).resolve().parents[1]


def test_run_synthesis_on_ray_commits_every_shard(ray_cluster, tmp_path):
    spec = JobSpec("cartpole", samples=6, shard_size=2, seed=5, check_fraction=0.0)
    seen = []
    progress = run_synthesis(
        "jobA", spec, tmp_path / "jobA", max_in_flight=2, on_progress=lambda p: seen.append(p.shards_done)
    )
    assert progress.samples_done == 6 and progress.shards_done == 3
    assert seen[-1] == 3
    table = Dataset(tmp_path / "jobA").read_table()
    assert sorted(table.column("sample_index").to_pylist()) == list(range(6))
    entries = Dataset(tmp_path / "jobA").manifest()
    assert all(e.summary["node_id"] for e in entries.values())
    # running again finds nothing to do and changes nothing
    again = run_synthesis("jobA", spec, tmp_path / "jobA", max_in_flight=2)
    assert again.samples_done == 6 and Dataset(tmp_path / "jobA").manifest() == entries


@pytest.mark.slow
def test_synth_killed_with_sigkill_resumes_without_duplicates(tmp_path):
    out = tmp_path / "ds"
    args = [
        *PAAMPC,
        "synth",
        "--samples",
        "20",
        "--shard-size",
        "2",
        "--workers",
        "2",
        "--out",
        str(out),
        "--seed",
        "3",
        "--check-fraction",
        "0",
        "--no-progress",
    ]
    env = dict(os.environ)
    proc = subprocess.Popen(
        args, cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    manifest = out / "_manifest"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and len(list(manifest.glob("shard-*.json"))) < 2:
        assert proc.poll() is None, "synth ended before it could be killed"
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {e.shard_index: e.file for e in Dataset(out).manifest().values()}
    assert 2 <= len(before) < 10, "killed mid-job"

    done = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "20 samples" in done.stdout
    ds = Dataset(out)
    entries = ds.manifest()
    assert len(entries) == 10
    for index, file in before.items():
        assert entries[index].file == file, "committed shards are not recomputed"
    table = ds.read_table()
    ids = table.column("sample_index")
    assert table.num_rows == 20 and pc.count_distinct(ids).as_py() == 20
    assert json.loads((out / "dataset.json").read_text())["samples"] == 20
