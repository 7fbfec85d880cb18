"""One leader per database: the process that holds the lease dispatches (synthesis scheduler,
training runner); every other `paampc serve` on the same database serves the API and takes over
when the leader dies.

The lease is held by the operating system on the leader's behalf, so a leader killed with -9
loses it at once, with no expiry to wait for: on PostgreSQL a session-level advisory lock on a
connection of its own (the server drops it when the connection closes), on SQLite an exclusive
``flock`` on a file beside the database (the kernel drops it when the process exits). A leader
that loses its lock connection steps down before it dispatches again.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import socket
import uuid
from collections.abc import Callable
from pathlib import Path

from sqlalchemy import Connection, Engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import SQLAlchemyError

from services.background import BackgroundLoop
from workers.errors import InvalidInputError

log = logging.getLogger("paampc.leader")

ADVISORY_KEY = 0x7061616D7063_00  # "paampc" and a role byte: one lease per database and role
"""Base of the PostgreSQL advisory-lock keys of the leases."""
ROLES = ("synthesis", "training", "campaign")
"""What a lease guards: the synthesis scheduler, the training runner (which a separate
``paampc training-service`` may hold instead of ``serve``), or the campaign runner."""


def instance_id() -> str:
    """This process's name in the store: host, pid and a random suffix (pids are reused)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


class _PostgresLease:
    def __init__(self, engine: Engine, key: int) -> None:
        self.engine = engine
        self.key = key
        self.conn: Connection | None = None

    def try_acquire(self) -> bool:
        try:
            if self.conn is None:
                self.conn = self.engine.connect().execution_options(isolation_level="AUTOCOMMIT")
            return bool(self.conn.execute(text("SELECT pg_try_advisory_lock(:k)"), {"k": self.key}).scalar())
        except SQLAlchemyError as exc:
            log.warning("leader lease: cannot reach the database: %s", str(exc).splitlines()[0])
            self.release()
            return False

    def holds(self) -> bool:
        """The lock connection still answers (the lock lives exactly as long as it)."""
        if self.conn is None:
            return False
        try:
            self.conn.execute(text("SELECT 1"))
            return True
        except SQLAlchemyError:
            self.release()
            return False

    def release(self) -> None:
        if self.conn is not None:
            with contextlib.suppress(SQLAlchemyError):  # a dead connection holds no lock either
                # discard the connection rather than return it to the pool: the session ends,
                # and with it the lock (a pooled session would keep holding it)
                self.conn.invalidate()
            self.conn = None


class _FileLease:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd: int | None = None

    def try_acquire(self) -> bool:
        if self.fd is None:
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            return False

    def holds(self) -> bool:
        return self.fd is not None

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the descriptor drops the flock
            self.fd = None


class LeaderElection:
    """Keeps trying for the lease of ``role`` (one of :data:`ROLES`); runs ``on_elected`` once it
    holds it and ``on_deposed`` when it loses it (then tries again). ``poll_s``: how often a
    follower tries, and how often a leader checks its lease; a follower takes over within about
    that long after the leader dies. ``owner``: this process's id (default: a new one)."""

    def __init__(
        self,
        engine: Engine,
        role: str,
        on_elected: Callable[[], None],
        on_deposed: Callable[[], None],
        poll_s: float = 1.0,
        owner: str | None = None,
    ) -> None:
        if role not in ROLES:
            raise InvalidInputError("role", f"must be one of {', '.join(ROLES)}")
        url = make_url(str(engine.url))
        if url.get_backend_name() == "postgresql":
            self._lease: _PostgresLease | _FileLease = _PostgresLease(engine, ADVISORY_KEY + ROLES.index(role))
        elif url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
            db = Path(url.database)
            self._lease = _FileLease(db.with_name(f"{db.name}.{role}.leader"))
        else:
            raise InvalidInputError("database_url", f"no leader lease for {url.get_backend_name()} databases")
        self.role = role
        self.id = owner or instance_id()
        """This process in logs and in the shards it dispatches."""
        self.on_elected, self.on_deposed = on_elected, on_deposed
        self.is_leader = False
        # a step that raises ends the thread, so that readiness reports it (``alive``)
        self._loop = BackgroundLoop("leader", self._step, log, interval_s=poll_s, retry_after_s=None)

    def start(self) -> None:
        """Try once now (so a lone service leads from its first request), then keep trying."""
        self._step()
        self._loop.start()

    def stop(self) -> None:
        """Step down (running ``on_deposed``) and release the lease."""
        self._loop.stop()
        if self.is_leader:
            self._depose()
        self._lease.release()

    @property
    def alive(self) -> bool:
        """Whether the election thread runs (it tries for, or checks, the lease)."""
        return self._loop.alive

    def _step(self) -> None:
        if self.is_leader:
            if not self._lease.holds():
                log.error("%s lease lost (%s): stopping dispatch", self.role, self.id)
                self._depose()
            return
        if self._lease.try_acquire():
            log.info("%s lease taken by %s: dispatching", self.role, self.id)
            self.is_leader = True
            try:
                self.on_elected()
            except SQLAlchemyError as exc:
                # the database went away between the lock and the start (a restart): step down
                # and try again at the next poll, as a follower would
                log.warning("%s: cannot start dispatching, the database is away: %s", self.role, _first_line(exc))
                self._depose()
                self._lease.release()

    def _depose(self) -> None:
        """Stop dispatching. A database that does not answer fails only the clean-up (queueing
        running work again), which the next leader's start does anyway: the thread goes on."""
        self.is_leader = False
        try:
            self.on_deposed()
        except SQLAlchemyError as exc:
            log.warning("%s: stepped down without clean-up, the database is away: %s", self.role, _first_line(exc))


def _first_line(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", None) or exc)
    return text.splitlines()[0] if text else type(exc).__name__
