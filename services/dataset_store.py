"""Parquet dataset store: shards committed atomically, a manifest that readers trust.

Layout of one dataset under the store root::

    <root>/<dataset_id>/dataset.json                  the job's specification (written once)
    <root>/<dataset_id>/shards/shard-000003.<uuid>.parquet
    <root>/<dataset_id>/_manifest/shard-000003.json   commit record, created exclusively

A shard is written to a temporary name, fsynced and renamed into place; only then is its
manifest entry created with O_EXCL. The first commit of a shard index wins; files of losing or
crashed attempts are orphans that readers never see (Delta Lake's commit protocol in small), and
the commit that wins removes the orphans of its index that earlier attempts left behind.

A full filesystem fails a commit with :class:`workers.errors.StoreFullError` and leaves nothing
of the attempt behind (no temporary file, no shard file without its manifest entry), so the
manifest never names a missing or partial file and a later attempt, once there is space, commits
the shard as if the first had never run.
"""

from __future__ import annotations

import json
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from services.files import space_checked, write_atomic
from workers.errors import DatasetError
from workers.job import JobSpec

SHARD_GLOB = "shard-*.json"


@dataclass(frozen=True)
class ManifestEntry:
    """The committed attempt of one shard."""

    shard_index: int
    file: str
    """File name under ``shards/``."""
    n_rows: int
    size_bytes: int
    summary: dict[str, object]
    """The shard task's :class:`workers.shard.ShardResult` as JSON."""


class Dataset:
    """One dataset directory: its spec, committed shards and readers."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.shard_dir = self.root / "shards"
        self.manifest_dir = self.root / "_manifest"

    @property
    def spec_path(self) -> Path:
        return self.root / "dataset.json"

    def create_or_verify(self, job_id: str, spec: JobSpec) -> None:
        """Write the dataset's spec, or check that an existing dataset is of the same job."""
        if self.view_path.exists():
            raise DatasetError(str(self.root), "is a training view (read-only); synthesise into another directory")
        with space_checked(self.root):
            self.shard_dir.mkdir(parents=True, exist_ok=True)
            self.manifest_dir.mkdir(parents=True, exist_ok=True)
        data = json.dumps({"job_id": job_id, **spec.to_json()}, sort_keys=True, indent=2).encode()
        if write_atomic(self.spec_path, data, exclusive=True):
            return
        existing = json.loads(self.spec_path.read_text())
        # compared as specs, so that a default written out by an older release still matches
        try:
            same = existing.get("job_id") == job_id and JobSpec.from_json(existing) == spec
        except (TypeError, ValueError, IndexError):  # not a job's spec at all
            same = False
        if not same:
            theirs, ours = existing, json.loads(data)
            diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
            raise DatasetError(
                str(self.root), f"holds a dataset with a different specification (differs in: {', '.join(diff)})"
            )

    def spec(self) -> dict[str, object]:
        if not self.spec_path.exists():
            raise DatasetError(str(self.root), "is not a paampc dataset (no dataset.json)")
        return json.loads(self.spec_path.read_text())

    @property
    def view_path(self) -> Path:
        return self.root / "view.json"

    @property
    def cancel_path(self) -> Path:
        return self.root / "_cancelled"

    def mark_cancelled(self) -> None:
        """Tell the shard tasks writing here to stop between samples (a marker on the shared store,
        so every node sees it without a connection to the service)."""
        self.root.mkdir(parents=True, exist_ok=True)
        write_atomic(self.cancel_path, b"cancelled\n", exclusive=True)

    def is_cancelled(self) -> bool:
        return self.cancel_path.exists()

    def manifest(self) -> dict[int, ManifestEntry]:
        """Committed shards by index."""
        entries: dict[int, ManifestEntry] = {}
        if not self.manifest_dir.exists():
            return entries
        for path in sorted(self.manifest_dir.glob(SHARD_GLOB)):
            raw = json.loads(path.read_text())
            entry = ManifestEntry(**raw)
            entries[entry.shard_index] = entry
        return entries

    def commit_shard(self, shard_index: int, table: pa.Table, summary: dict[str, object]) -> ManifestEntry:
        """Write a shard atomically and record it; returns the entry that counts (this
        attempt's, or an earlier attempt's that committed first). A full filesystem raises
        :class:`workers.errors.StoreFullError` with nothing of this attempt left on disk."""
        with space_checked(self.root):
            self.shard_dir.mkdir(parents=True, exist_ok=True)
            self.manifest_dir.mkdir(parents=True, exist_ok=True)
        name = f"shard-{shard_index:06d}.{uuid.uuid4().hex[:12]}.parquet"
        final = self.shard_dir / name
        manifest_path = self.manifest_dir / f"shard-{shard_index:06d}.json"
        try:
            write_atomic(final, lambda tmp: pq.write_table(table, tmp, compression="zstd"))
            size = final.stat().st_size
        except FileNotFoundError:
            # an attempt that committed meanwhile removed our file (unfinished or not) as an orphan
            if not manifest_path.exists():
                raise
            return ManifestEntry(**json.loads(manifest_path.read_text()))
        entry = ManifestEntry(shard_index, name, table.num_rows, size, summary)
        try:
            recorded = write_atomic(manifest_path, json.dumps(entry.__dict__).encode(), exclusive=True)
        except BaseException:
            # no entry names our file (unless the link went through and only the directory's
            # fsync failed): an orphan that only takes space
            if not (manifest_path.exists() and json.loads(manifest_path.read_text())["file"] == name):
                final.unlink(missing_ok=True)
            raise
        if recorded:
            self._remove_orphans(shard_index, name)
            return entry
        final.unlink(missing_ok=True)  # another attempt committed first; ours is an orphan
        return ManifestEntry(**json.loads(manifest_path.read_text()))

    def _remove_orphans(self, shard_index: int, committed: str) -> None:
        """Delete the files of shard ``shard_index`` other than the committed one: finished or
        unfinished files of crashed, timed-out or losing attempts. Readers never listed them (the
        manifest decides), so this only frees the disk; an attempt still writing notices in
        :meth:`commit_shard` that the shard is committed."""
        prefix = f"shard-{shard_index:06d}."
        for path in self.shard_dir.iterdir():
            name = path.name.removeprefix(".")
            if name.startswith(prefix) and path.name != committed:
                path.unlink(missing_ok=True)

    def shard_path(self, entry: ManifestEntry) -> Path:
        return self.shard_dir / entry.file

    def arrow_dataset(self, entries: dict[int, ManifestEntry] | None = None) -> pads.Dataset:
        """The committed shard files (or those of ``entries``, a manifest snapshot) in shard order
        as one ``pyarrow.dataset``: scans read only the columns and row groups they ask for, and
        only files the manifest names (orphans beside them are never listed)."""
        entries = self.manifest() if entries is None else entries
        if not entries:
            raise DatasetError(str(self.root), "has no committed shards")
        return pads.dataset([str(self.shard_path(entries[i])) for i in sorted(entries)], format="parquet")

    def read_table(self, entries: dict[int, ManifestEntry] | None = None) -> pa.Table:
        """All committed rows (or those of ``entries``, a manifest snapshot), in shard order."""
        entries = self.manifest() if entries is None else entries
        if not entries:
            raise DatasetError(str(self.root), "has no committed shards")
        tables = [pq.read_table(self.shard_path(entries[i])) for i in sorted(entries)]
        return pa.concat_tables(tables)


def column_matrix(column: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """(rows, size) float64 array of a column of fixed-size rows without nulls: a plain
    ``fixed_size_list`` or a ``fixed_shape_tensor`` (each row raveled row-major, as written)."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    if isinstance(column, pa.ExtensionArray):
        column = column.storage
    return np.asarray(column.flatten(), dtype=float).reshape(len(column), column.type.list_size)


TRAINING_COLUMNS = ("x0", "u0", "du0_dtheta", "du0_dx0")
"""What training reads of a row (besides its status): the state, u*_0, ∂u*_0/∂θ and ∂u*_0/∂x0."""


def write_training_view(source: Path, out: Path) -> ManifestEntry:
    """A compact copy of ``source`` that training reads as it reads the dataset: its committed ok
    rows, only :data:`TRAINING_COLUMNS`, in float32 (~0.3 kB a wheelbot row against ~40 kB with
    the trajectories and multipliers), one shard, the source's schema metadata and job spec kept
    in ``view.json``. Small enough to commit, so that data outlives the machine that made it; the
    job spec is the command that rebuilds the source. float32 keeps 7 digits, beyond what the
    labels' solver tolerance (1e-8 on the KKT residual) and the networks resolve."""
    src, view = Dataset(source), Dataset(out)
    entries = src.manifest()
    arrow = src.arrow_dataset(entries)
    missing = [c for c in TRAINING_COLUMNS if c not in arrow.schema.names]
    if missing:
        raise DatasetError(str(source), f"has no {', '.join(missing)} columns (written before schema 2)")
    if view.root.exists() and any(view.root.iterdir()):
        raise DatasetError(str(out), "exists and is not empty; a view is written once")
    meta = json.loads(arrow.schema.metadata[b"paampc"])
    nx, nu, nt = (len(meta[k]) for k in ("state_names", "input_names", "parameter_names"))
    shapes = {"x0": [nx], "u0": [nu], "du0_dtheta": [nu, nt], "du0_dx0": [nu, nx]}
    table = arrow.to_table(columns=["status", *TRAINING_COLUMNS], filter=pads.field("status") == "ok")
    fields = [table.schema.field("status")] + [
        pa.field(n, pa.list_(pa.float32(), int(np.prod(shapes[n]))), metadata={"shape": json.dumps(shapes[n])})
        for n in TRAINING_COLUMNS
    ]
    columns = [table.column("status")] + [
        pa.FixedSizeListArray.from_arrays(
            pa.array(column_matrix(table.column(n)).ravel(), pa.float32()), f.type.list_size
        )
        for n, f in zip(TRAINING_COLUMNS, fields[1:], strict=True)
    ]
    compact = pa.Table.from_arrays(columns, schema=pa.schema(fields, metadata=arrow.schema.metadata))
    view.root.mkdir(parents=True, exist_ok=True)
    summary = {
        "source": str(source),
        "source_shards": len(entries),
        "source_rows": sum(e.n_rows for e in entries.values()),
        "ok_rows": compact.num_rows,
        "dtype": "float32",
        "columns": ["status", *TRAINING_COLUMNS],
    }
    spec = src.spec() if src.spec_path.exists() else None
    description = json.dumps({**summary, "job": spec}, indent=2, sort_keys=True).encode()
    write_atomic(view.view_path, description, exclusive=True)
    return view.commit_shard(0, compact, summary)
