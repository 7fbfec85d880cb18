"""Parquet dataset store: shards committed atomically, a manifest that readers trust.

Layout of one dataset under the store root::

    <root>/<dataset_id>/dataset.json                  the job's specification (written once)
    <root>/<dataset_id>/shards/shard-000003.<uuid>.parquet
    <root>/<dataset_id>/_manifest/shard-000003.json   commit record, created exclusively

A shard is written to a temporary name, fsynced and renamed into place; only then is its
manifest entry created with O_EXCL. The first commit of a shard index wins; files of losing or
crashed attempts are orphans that readers never see (Delta Lake's commit protocol in small).
"""

from __future__ import annotations

import json
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from workers.errors import DatasetError
from workers.job import JobSpec

SHARD_GLOB = "shard-*.json"


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_exclusive(path: Path, data: bytes) -> bool:
    """Create ``path`` with ``data`` unless it exists; True if this call created it."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    try:
        os.link(tmp, path)  # atomic, fails if the target exists: O_EXCL semantics, complete content
        created = True
    except FileExistsError:
        created = False
    finally:
        tmp.unlink()
    _fsync_dir(path.parent)
    return created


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
        self.shard_dir.mkdir(parents=True, exist_ok=True)
        self.manifest_dir.mkdir(parents=True, exist_ok=True)
        data = json.dumps({"job_id": job_id, **spec.to_json()}, sort_keys=True, indent=2).encode()
        if _write_exclusive(self.spec_path, data):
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
    def cancel_path(self) -> Path:
        return self.root / "_cancelled"

    def mark_cancelled(self) -> None:
        """Tell the shard tasks writing here to stop between samples (a marker on the shared store,
        so every node sees it without a connection to the service)."""
        self.root.mkdir(parents=True, exist_ok=True)
        _write_exclusive(self.cancel_path, b"cancelled\n")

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
        attempt's, or an earlier attempt's that committed first)."""
        self.shard_dir.mkdir(parents=True, exist_ok=True)
        self.manifest_dir.mkdir(parents=True, exist_ok=True)
        name = f"shard-{shard_index:06d}.{uuid.uuid4().hex[:12]}.parquet"
        final = self.shard_dir / name
        tmp = self.shard_dir / f".{name}.tmp"
        pq.write_table(table, tmp, compression="zstd")
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        _fsync_dir(self.shard_dir)
        entry = ManifestEntry(shard_index, name, table.num_rows, final.stat().st_size, summary)
        manifest_path = self.manifest_dir / f"shard-{shard_index:06d}.json"
        if _write_exclusive(manifest_path, json.dumps(entry.__dict__).encode()):
            return entry
        final.unlink(missing_ok=True)  # another attempt committed first; ours is an orphan
        return ManifestEntry(**json.loads(manifest_path.read_text()))

    def shard_path(self, entry: ManifestEntry) -> Path:
        return self.shard_dir / entry.file

    def read_table(self, entries: dict[int, ManifestEntry] | None = None) -> pa.Table:
        """All committed rows (or those of ``entries``, a manifest snapshot), in shard order."""
        entries = self.manifest() if entries is None else entries
        if not entries:
            raise DatasetError(str(self.root), "has no committed shards")
        tables = [pq.read_table(self.shard_path(entries[i])) for i in sorted(entries)]
        return pa.concat_tables(tables)
