"""What a command checks before it starts: files and directories, the database, the Ray address;
and the one-line form of an error."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from workers.errors import (
    InvalidInputError,
    ServiceUnavailableError,
)


def missing_or_file(path: Path) -> str:
    return "a file" if path.exists() else "no such directory"


def output_dir(path: Path, option: str) -> Path:
    """A directory to write: refused before any work where a file stands in its place."""
    if path.exists() and not path.is_dir():
        raise InvalidInputError(option, f"{path} is a file, not a directory")
    return path


def data_dir(path: Path) -> Path:
    """--data-dir, created where it is missing (the SQLite file lives below it)."""
    output_dir(path, "--data-dir")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError("--data-dir", f"cannot create {path}: {exc.strerror or exc}") from None
    return path


@contextmanager
def database(url: str) -> Iterator[None]:
    """Opening the job store: SQLAlchemy's errors become paampc's (a malformed URL is a bad
    --database-url, a database that does not answer an unreachable service)."""
    import sqlalchemy.exc
    from sqlalchemy.engine import make_url

    try:
        yield
    except sqlalchemy.exc.ArgumentError as exc:  # no such dialect, or not a URL at all
        raise InvalidInputError("--database-url", one_line(exc)) from None
    except (sqlalchemy.exc.OperationalError, sqlalchemy.exc.InterfaceError) as exc:
        shown = make_url(url).render_as_string(hide_password=True)
        raise ServiceUnavailableError("database", shown, one_line(exc.orig or exc)) from None


def check_ray(address: str | None) -> None:
    """Fails at once where nothing listens on the Ray address: ray.init retries it for minutes.

    Only HOST:PORT and ray://HOST:PORT are probed; anything else ("auto", none) is Ray's to judge.
    """
    address = address or os.environ.get("RAY_ADDRESS")
    host, _, port = (address or "").removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as exc:
        raise ServiceUnavailableError("Ray cluster", str(address), exc.strerror or str(exc)) from None


def one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__
