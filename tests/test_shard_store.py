"""Shard rows, their schema and the atomic commit protocol of the dataset store."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from services.dataset_store import Dataset
from workers.errors import DatasetError, InvalidInputError
from workers.job import JobSpec
from workers.shard import SCHEMA_VERSION, run_shard

SPEC = JobSpec("cartpole", 6, shard_size=3, seed=11, check_fraction=1.0)


@pytest.fixture(scope="module")
def shard():
    return run_shard(SPEC.shard("t", 1))


def test_rows_schema_and_tensors_survive_parquet(shard, tmp_path):
    table, summary = shard
    path = tmp_path / "s.parquet"
    pq.write_table(table, path)
    back = pq.read_table(path)
    assert back.num_rows == 3 and summary.n_rows == 3
    assert back.column("sample_index").to_pylist() == [3, 4, 5]
    du_type = back.schema.field("du_dtheta").type
    assert isinstance(du_type, pa.FixedShapeTensorType) and du_type.shape == [40, 1, 5]
    meta = json.loads(back.schema.metadata[b"paampc"])
    assert meta["parameter_names"] == ["m_add", "M", "C1", "C2", "C3"]
    assert meta["system"] == "cartpole" and meta["horizon"] == 40 and meta["seed"] == 11
    frame = back.to_pandas()
    assert set(frame["status"]) <= {"ok", "degenerate", "infeasible", "failed"}
    ok = frame["status"] == "ok"
    arr = back.column("du_dtheta").combine_chunks()
    for i, is_ok in enumerate(ok):
        assert arr[i].is_valid == is_ok  # failed and degenerate samples have null sensitivities, never NaN
    assert frame.loc[ok, "fd_checked"].all()
    assert (frame.loc[ok, "fd_max_rel_error"] <= 1e-3).mean() >= 0.5


def test_shard_is_deterministic(shard):
    again, _ = run_shard(SPEC.shard("t", 1))
    a, b = shard[0], again
    np.testing.assert_array_equal(
        a.column("x0").combine_chunks().to_numpy_ndarray(), b.column("x0").combine_chunks().to_numpy_ndarray()
    )
    assert a.column("cost").to_pylist() == b.column("cost").to_pylist()


def test_commit_is_exclusive_and_orphans_are_invisible(shard, tmp_path):
    table, summary = shard
    ds = Dataset(tmp_path / "d")
    ds.create_or_verify("t", SPEC)
    # earlier attempts of shard 1 that crashed before committing: one mid-write, one after its rename
    (ds.shard_dir / ".shard-000001.crashed.parquet.tmp").write_bytes(b"partial")
    (ds.shard_dir / "shard-000001.renamed.parquet").write_bytes(b"never committed")
    first = ds.commit_shard(1, table, summary.to_json())
    assert [p.name for p in ds.shard_dir.iterdir()] == [first.file]  # the commit removed them
    second = ds.commit_shard(1, table.slice(0, 1), summary.to_json())  # a late duplicate attempt
    assert second == first
    assert len(list(ds.shard_dir.glob("*.parquet"))) == 1
    (ds.shard_dir / ".shard-000002.crashed.parquet.tmp").write_bytes(b"partial")  # a crash mid-write
    pq.write_table(table, ds.shard_dir / "shard-000002.orphan.parquet")  # readable, never committed
    assert list(ds.manifest()) == [1]
    assert ds.read_table().num_rows == 3
    assert ds.arrow_dataset().count_rows() == 3 and ds.arrow_dataset().files == [str(ds.shard_path(first))]


def test_flat_first_step_columns_read_without_extension_types(shard, tmp_path):
    """pandas, DuckDB and polars read u0, du0_dtheta and du0_dx0 as plain lists of doubles equal to
    the first step of the tensors (and the sensitivity rows of non-ok samples are null)."""
    import duckdb
    import polars as pl

    table, _ = shard
    path = tmp_path / "s.parquet"
    pq.write_table(table, path)
    back = pq.read_table(path)
    assert json.loads(back.schema.metadata[b"paampc"])["schema_version"] == SCHEMA_VERSION
    for name, shape in (("u0", [1]), ("du0_dtheta", [1, 5]), ("du0_dx0", [1, 4])):
        field = back.schema.field(name)
        assert field.type == pa.list_(pa.float64(), int(np.prod(shape)))
        assert json.loads(field.metadata[b"shape"]) == shape
    ok = [s == "ok" for s in back.column("status").to_pylist()]
    assert any(ok)
    u = back.column("u_opt").combine_chunks().to_numpy_ndarray()[:, 0, :]
    du = back.column("du_dtheta").combine_chunks()

    frame = back.to_pandas()
    np.testing.assert_array_equal(np.stack(frame["u0"]), u)
    polars = pl.read_parquet(path, columns=["status", "u0", "du0_dtheta", "du0_dx0"])
    assert polars.schema["du0_dtheta"] == pl.Array(pl.Float64, 5)
    duck = duckdb.sql(f"SELECT status, u0, du0_dtheta, du0_dx0 FROM '{path}' ORDER BY sample_index").fetchall()
    for i, is_ok in enumerate(ok):
        np.testing.assert_array_equal(polars["u0"][i].to_numpy(), u[i])
        assert duck[i][1] == u[i].tolist()
        if is_ok:
            first = du[i].to_numpy()[0].ravel()
            np.testing.assert_array_equal(np.asarray(frame["du0_dtheta"][i]), first)
            np.testing.assert_array_equal(polars["du0_dtheta"][i].to_numpy(), first)
            assert duck[i][2] == first.tolist() and len(duck[i][3]) == 4
        else:
            assert frame["du0_dx0"][i] is None and polars["du0_dx0"][i] is None and duck[i][3] is None


def test_dataset_spec_mismatch_is_refused(tmp_path):
    ds = Dataset(tmp_path / "d")
    ds.create_or_verify("d", JobSpec("cartpole", 10, seed=0))
    ds.create_or_verify("d", JobSpec("cartpole", 10, seed=0))
    with pytest.raises(DatasetError, match="seed"):
        ds.create_or_verify("d", JobSpec("cartpole", 10, seed=1))
    with pytest.raises(DatasetError, match="job_id"):
        ds.create_or_verify("other", JobSpec("cartpole", 10, seed=0))


def test_a_dataset_written_before_later_fields_still_resumes(tmp_path):
    ds = Dataset(tmp_path / "d")
    spec = JobSpec("cartpole", 10, seed=0)
    # an older release wrote the later fields out at their defaults, and options as {}
    old = {"job_id": "d", **spec.to_json(), "rollout_steps": 40, "policy_model": None, "options": {}}
    ds.spec_path.parent.mkdir(parents=True)
    ds.spec_path.write_text(json.dumps(old))
    ds.create_or_verify("d", spec)
    with pytest.raises(DatasetError, match="rollout_steps"):
        ds.create_or_verify("d", JobSpec("cartpole", 10, seed=0, sampling="closed_loop", rollout_steps=5))


def test_bad_region_is_rejected():
    with pytest.raises(InvalidInputError) as err:
        run_shard(JobSpec("cartpole", 1, region=((0.1, -1, -1, -1), (-0.1, 1, 1, 1))).shard("t", 0))
    assert err.value.field == "region.x" and "below" in err.value.reason


def test_histograms_are_kept_until_a_shard_commits(shard, tmp_path):
    from services.dataset_stats import dataset_histograms

    table, summary = shard
    ds = Dataset(tmp_path / "ds")
    ds.create_or_verify("t", SPEC)
    ds.commit_shard(0, table, summary.to_json())
    first = dataset_histograms(ds, bins=5)
    assert first["rows"] == 3 and len(first["states"]) == 4
    path = ds.shard_path(ds.manifest()[0])
    moved = path.with_suffix(".away")
    path.rename(moved)  # a poll with nothing new committed reads no shard file
    try:
        assert dataset_histograms(ds, bins=5) == first
    finally:
        moved.rename(path)
    ds.commit_shard(1, table, summary.to_json())
    assert dataset_histograms(ds, bins=5)["rows"] == 6  # a new shard is counted at once
