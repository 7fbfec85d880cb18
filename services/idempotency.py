"""Idempotent creation: one ``Idempotency-Key`` names one record, however many requests carry it.

Jobs, trainings and studies each have a unique ``idempotency_key`` column and the SHA-256 of
the request body beside it (``request_hash``). :func:`create_once` inserts the new record; when
the key is taken already, whether by an earlier request or by one that commits in the same
instant, it returns the existing record, or refuses a different body with a ConflictError.
The database's unique constraint decides the race, so this holds across threads, processes
and API replicas on SQLite and PostgreSQL alike.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from typing import TypeVar

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from services.models import JobRow, StudyRow, TrainingRow
from workers.errors import ConflictError

Row = TypeVar("Row", JobRow, TrainingRow, StudyRow)
"""A table with ``idempotency_key`` (unique), ``request_hash``, ``id`` and ``state`` columns."""


def request_hash(body: dict) -> str:
    """SHA-256 of a request body as canonical JSON: equal bodies give equal hashes."""
    return hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).hexdigest()


def create_once(
    session: Callable[[], Session],
    table: type[Row],
    kind: str,
    key: str | None,
    digest: str,
    build: Callable[[Session], Row],
) -> tuple[Row, bool]:
    """Insert the record ``build`` adds to a session, once per idempotency ``key``.

    ``build`` validates, adds the record (and any rows that belong to it) to the session it is
    given and returns the record, with ``idempotency_key=key`` and ``request_hash=digest``;
    it is not called when the key is known already. Returns (record, created). A key used
    before with another body raises ConflictError naming the record of that key.
    """
    if key is not None:
        existing = _by_key(session, table, key)
        if existing is not None:
            return _same_or_conflict(existing, kind, digest), False
    with session() as s:
        row = build(s)
        try:
            s.commit()
        except IntegrityError:
            s.rollback()
            if key is None:
                raise
            # a concurrent request with this key committed between the look-up and the insert
            existing = _by_key(session, table, key)
            if existing is None:
                raise  # the violation was another constraint's
            return _same_or_conflict(existing, kind, digest), False
        return row, True


def _by_key(session: Callable[[], Session], table: type[Row], key: str) -> Row | None:
    with session() as s:
        return s.scalar(select(table).where(table.idempotency_key == key))


def _same_or_conflict(row: Row, kind: str, digest: str) -> Row:
    if row.request_hash != digest:
        raise ConflictError(kind, row.id, row.state, "this Idempotency-Key was used with a different body")
    return row
