"""The one way the service puts a file in place: written beside it under a temporary name,
fsynced, renamed (or linked) over the final name, and the directory fsynced, so that after a
crash the final name holds either nothing (or its old content) or the whole new content, and a
file written later (a manifest entry, a model card) never survives one written before it.
"""

from __future__ import annotations

import contextlib
import errno
import os
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

from workers.errors import StoreFullError

NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
"""The errors of a full filesystem or a spent quota: freeing space makes the same write pass."""


@contextlib.contextmanager
def space_checked(path: Path) -> Iterator[None]:
    """Raise a full filesystem met in the block as :class:`StoreFullError` (``path``: what it
    writes), so callers tell it from other failures by its type (retryable) and not its errno."""
    try:
        yield
    except OSError as exc:
        if exc.errno in NO_SPACE:
            raise StoreFullError(str(path), os.strerror(exc.errno)) from exc
        raise


def fsync_dir(path: Path) -> None:
    """Make the entries of directory ``path`` (a rename, a new link) durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, content: bytes | Callable[[Path], object], exclusive: bool = False) -> bool:
    """Put ``content`` at ``path`` all at once: ``content`` is the bytes, or a function that writes
    the file at the path it is given (``pq.write_table``, ``torch.save``, ...).

    With ``exclusive`` the file is created only if ``path`` does not exist (a hard link, which fails
    on an existing target: O_EXCL semantics with complete content); otherwise it replaces ``path``.
    Returns True if this call put its content at ``path`` (always, unless ``exclusive`` and it
    existed). Raises what writing raises, FileNotFoundError too when another process removed the
    temporary file meanwhile, and a full filesystem as :class:`StoreFullError`; the temporary file
    is gone either way. ``content`` as a function that raises something else than OSError when
    the disk fills up (``torch.save`` does) is not recognised as full: hand such content as bytes.
    """
    with space_checked(path):
        return _write_atomic(path, content, exclusive)


def _write_atomic(path: Path, content: bytes | Callable[[Path], object], exclusive: bool) -> bool:
    # the temporary name keeps the final one after a dot: a reader globbing "shard-*" skips it, and
    # a cleanup matching the final name's prefix (Dataset._remove_orphans) finds it
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        if isinstance(content, bytes):
            tmp.write_bytes(content)
        else:
            content(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        if exclusive:
            try:
                os.link(tmp, path)
            except FileExistsError:
                return False
        else:
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)
    return True
