"""A full disk under the dataset store and under the models (issue 25), on a real small filesystem:
a 4 MiB tmpfs (or, where tmpfs cannot be mounted, a loop-mounted ext4 image) filled up to a few
pages. A shard commit fails cleanly, the job shows the error and waits (an attempt lost to a full
store is not counted), no manifest entry names a missing or partial file, and once space is freed
the job finishes by itself with exactly its rows. A model save fails cleanly too: no model.json
over missing artifacts, nothing left behind, and the same save passes once there is space.

Mounting needs privileges (root or CAP_SYS_ADMIN): without them these tests skip, saying so."""

from __future__ import annotations

import errno
import io
import math
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from api.app import create_app
from services.dataset_store import Dataset
from services.model_store import ARTIFACT_FILES, save_model
from services.service import ServiceSettings, SynthesisService
from tests.helpers import ROOT, job_spec, wait_for, wait_training
from workers.errors import StoreFullError
from workers.model_card import CARD_FILE, load_model_card
from workers.shard import run_shard

PAGE = 4096


def _mount_small(where: Path) -> str:
    """Mount a 4 MiB filesystem at ``where``: tmpfs, else an ext4 image on a loop device; returns
    how, or raises OSError with the reasons both failed."""
    where.mkdir()
    tmpfs = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(where)], capture_output=True)
    if tmpfs.returncode == 0:
        return "tmpfs"
    image = where.with_suffix(".img")
    with open(image, "wb") as fh:
        fh.truncate(4 * 2**20)
    mkfs = subprocess.run(["mkfs.ext4", "-q", "-F", "-m", "0", "-b", "4096", str(image)], capture_output=True)
    loop = subprocess.run(["mount", "-o", "loop", str(image), str(where)], capture_output=True)
    if mkfs.returncode == 0 and loop.returncode == 0:
        return "loop"
    reasons = [p.stderr.decode(errors="replace").strip() for p in (tmpfs, mkfs, loop) if p.returncode]
    raise OSError(f"cannot mount a small filesystem: {'; '.join(reasons)}")


@pytest.fixture
def small_fs(tmp_path) -> Iterator[Path]:
    """A 4 MiB filesystem mounted for this test (skips where mounting is not permitted)."""
    mount = tmp_path / "small"
    if not shutil.which("mount"):
        pytest.skip("no mount command")
    try:
        _mount_small(mount)
    except OSError as exc:
        pytest.skip(f"a full-disk test needs a small filesystem of its own (root or CAP_SYS_ADMIN): {exc}")
    try:
        yield mount
    finally:
        if subprocess.run(["umount", str(mount)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _fill(mount: Path, leave_pages: int = 0) -> Path:
    """Fill ``mount`` up, then free ``leave_pages`` pages (of 4 KiB, the block size of both
    filesystems) again; returns the filler file."""
    filler = mount / f"filler-{time.monotonic_ns()}"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
    chunk = b"\xff" * (64 * PAGE)
    try:
        while True:  # until the disk is full even once the filler is on it (ext4 reserves blocks
            # for delayed allocation that it gives back at the fsync)
            try:
                while True:
                    os.write(fd, chunk)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
            os.fsync(fd)
            try:
                os.write(fd, chunk[:PAGE])
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
                break
    finally:
        os.close(fd)
    size = filler.stat().st_size
    # writable again: ``leave_pages`` pages (ext4's statvfs shows more: the blocks it keeps back
    # for its metadata, which no file gets either)
    os.truncate(filler, max(0, size // PAGE * PAGE - leave_pages * PAGE))
    return filler


def _no_space_left(mount: Path) -> None:
    for filler in mount.glob("filler-*"):
        filler.unlink()


def _committed_files_are_whole(dataset: Dataset, settled: bool = True) -> int:
    """Every manifest entry names a file that is there and reads back with its rows; ``settled``
    (no attempt under way): the shard directory holds nothing else, no partial or temporary file.
    Returns the rows."""
    entries = dataset.manifest()
    for entry in entries.values():
        path = dataset.shard_path(entry)
        assert path.stat().st_size == entry.size_bytes
        assert pq.read_metadata(path).num_rows == entry.n_rows
    if settled and dataset.shard_dir.exists():
        assert {p.name for p in dataset.shard_dir.iterdir()} == {e.file for e in entries.values()}
    return sum(e.n_rows for e in entries.values())


# -- the dataset store ------------------------------------------------------------------------------


def test_a_full_store_fails_a_commit_and_leaves_nothing_of_it(small_fs):
    spec = job_spec(samples=4, shard_size=4)
    dataset = Dataset(small_fs / "ds")
    dataset.create_or_verify("j", spec)
    table, summary = run_shard(spec.shard("j", 0), lambda: False)
    buffer = io.BytesIO()
    pq.write_table(table, buffer, compression="zstd")
    shard_pages = math.ceil(len(buffer.getvalue()) / PAGE)

    # no room for the shard file
    filler = _fill(small_fs)
    with pytest.raises(StoreFullError, match="No space left on device"):
        dataset.commit_shard(0, table, summary.to_json())
    assert dataset.manifest() == {} and _committed_files_are_whole(dataset) == 0
    filler.unlink()

    # room for the shard file but not for its manifest entry: the file goes again
    filler = _fill(small_fs, leave_pages=shard_pages)
    with pytest.raises(StoreFullError):
        dataset.commit_shard(0, table, summary.to_json())
    assert dataset.manifest() == {} and _committed_files_are_whole(dataset) == 0
    assert list(dataset.manifest_dir.iterdir()) == []
    filler.unlink()

    entry = dataset.commit_shard(0, table, summary.to_json())
    assert entry.n_rows == 4 and _committed_files_are_whole(dataset) == 4


def test_a_job_waits_for_space_and_finishes_once_there_is_some(ray_cluster, database_url, small_fs, tmp_path):
    samples, shard_size = 8, 4
    # one attempt per shard: an attempt lost to the full store must not count, or the job fails
    settings = ServiceSettings(
        data_dir=tmp_path / "data",
        database_url=database_url,
        store=str(small_fs / "datasets"),
        max_in_flight=1,
        max_attempts=1,
        run_training=False,
    )
    service = SynthesisService(settings)
    try:
        with TestClient(create_app(service=service), base_url="http://127.0.0.1") as c:
            _fill(small_fs, leave_pages=2)  # the dataset's spec fits, a shard of 4 samples does not
            body = {"system": "cartpole", "samples": samples, "shard_size": shard_size, "seed": 12}
            job_id = c.post("/api/v1/jobs", json={**body, "check_fraction": 0.0}).json()["id"]
            dataset = Dataset(service.store_root / job_id)

            deadline = time.monotonic() + 120
            while True:  # two attempts lost to the full store (the dispatch back-off doubled)
                job = c.get(f"/api/v1/jobs/{job_id}").json()
                assert job["state"] in ("queued", "running"), job
                assert _committed_files_are_whole(dataset, settled=False) == 0  # an attempt may be writing
                if service.scheduler is not None and service.scheduler._full_backoff_s >= 2:
                    break
                assert time.monotonic() < deadline, job
                time.sleep(0.2)
            assert job["error"].startswith("waiting for space in the dataset store"), job
            assert "No space left on device" in job["error"]
            shards = c.get(f"/api/v1/jobs/{job_id}/shards").json()["items"]
            assert "No space left on device" in shards[0]["last_error"]
            assert c.get("/api/v1/health/ready").status_code == 200  # a full store is the job's, not the service's

            _no_space_left(small_fs)
            final = wait_for(c, job_id, {"succeeded", "failed", "cancelled"})
            assert final["state"] == "succeeded" and final["error"] is None, final
            assert _committed_files_are_whole(dataset) == samples
            assert sorted(dataset.read_table().column("sample_index").to_pylist()) == list(range(samples))
            shards = c.get(f"/api/v1/jobs/{job_id}/shards").json()["items"]
            assert [sh["attempts"] for sh in shards] == [1, 1]  # the attempts lost to the full store not counted
            assert c.get(f"/api/v1/datasets/{job_id}").json()["rows"] == samples
    finally:
        service.close()


# -- model saves ------------------------------------------------------------------------------------


def _shipped_card_and_state():
    import torch

    card = load_model_card(ROOT / "models" / "cartpole")
    state = {f"w{i}": torch.as_tensor(w) for i, w in enumerate(card.action_net.weights)}
    return card, state


def test_a_full_disk_fails_a_model_save_and_leaves_nothing_of_it(small_fs):
    import torch

    card, state = _shipped_card_and_state()
    weights = io.BytesIO()
    torch.save(state, weights)
    out = small_fs / "model"
    # nothing written; the weights written and the ONNX export (some 70 pages) not
    for leave in (0, math.ceil(len(weights.getvalue()) / PAGE) + 1):
        filler = _fill(small_fs, leave_pages=leave)
        with pytest.raises(StoreFullError, match="No space left on device"):
            save_model(card, state, out)
        assert not out.exists() or list(out.iterdir()) == []
        filler.unlink()
    save_model(card, state, out)
    assert {p.name for p in out.iterdir()} == {*ARTIFACT_FILES, CARD_FILE}
    assert load_model_card(out).system == "cartpole"


TINY = {
    "action_hidden": [8, 8],
    "sensitivity_hidden": [8, 8],
    "epochs": 3,
    "batch_size": 32,
    "validation_instances": 0,
}


def test_a_training_on_a_full_disk_fails_cleanly_and_passes_once_there_is_space(
    ray_cluster, database_url, small_fs, tmp_path
):
    settings = ServiceSettings(
        data_dir=small_fs, database_url=database_url, store=str(tmp_path / "datasets"), max_in_flight=2
    )
    service = SynthesisService(settings)
    try:
        with TestClient(create_app(service=service), base_url="http://127.0.0.1") as c:
            body = {"system": "cartpole", "samples": 24, "shard_size": 12, "seed": 8, "check_fraction": 0.0}
            dataset_id = wait_for(c, c.post("/api/v1/jobs", json=body).json()["id"], {"succeeded"})["id"]

            _fill(small_fs, leave_pages=2)  # the progress file fits, the artifacts do not
            tid = c.post("/api/v1/trainings", json={"dataset_id": dataset_id, **TINY}).json()["id"]
            row = wait_training(c, tid, {"succeeded", "failed"})
            assert row["state"] == "failed" and "No space left on device" in row["error"], row
            assert row["model_id"] is None and c.get(f"/api/v1/models/{tid}").status_code == 404
            out = service.models_root / tid
            assert not (out / CARD_FILE).exists() and not any((out / name).exists() for name in ARTIFACT_FILES)

            _no_space_left(small_fs)
            again = c.post("/api/v1/trainings", json={"dataset_id": dataset_id, **TINY}).json()["id"]
            row = wait_training(c, again, {"succeeded", "failed"})
            assert row["state"] == "succeeded", row
            model = c.get(f"/api/v1/models/{row['model_id']}").json()
            assert c.get(model["artifacts"]["json"]).status_code == 200
            assert load_model_card(service.models_root / again).system == "cartpole"
    finally:
        service.close()
