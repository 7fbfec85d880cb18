"""Bearer tokens with scopes: ``admin`` (everything) and ``robot`` (ask/tell on one study).
Only a SHA-256 of each token is stored; the token is shown once, when it is created."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import uuid

from sqlalchemy import func, select

from services.job_store import JobStore
from services.models import StudyRow, TokenRow, get_or_not_found, utcnow
from workers.errors import InvalidInputError

SCOPES = ("admin", "robot")


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


class TokenStore:
    def __init__(self, jobs: JobStore) -> None:
        self.session = jobs.session

    def create(self, scope: str, name: str = "", study_id: str | None = None) -> tuple[TokenRow, str]:
        """A new token; returns (record, the token itself — print it once)."""
        if scope not in SCOPES:
            raise InvalidInputError("scope", f"must be one of {', '.join(SCOPES)}")
        if (scope == "robot") != (study_id is not None):
            raise InvalidInputError("study", "a robot token needs a study; an admin token takes none")
        token = "paampc_" + secrets.token_urlsafe(32)
        with self.session() as s:
            if study_id is not None:
                get_or_not_found(s, StudyRow, study_id, "study")
            row = TokenRow(
                id=uuid.uuid4().hex[:16],
                name=name or scope,
                token_hash=_digest(token),
                scope=scope,
                study_id=study_id,
                created_at=utcnow(),
            )
            s.add(row)
            s.commit()
            return row, token

    def verify(self, token: str) -> TokenRow | None:
        """The live record of ``token``, or None."""
        digest = _digest(token)
        with self.session() as s:
            row = s.scalar(select(TokenRow).where(TokenRow.token_hash == digest, TokenRow.revoked_at.is_(None)))
        if row is None or not hmac.compare_digest(row.token_hash, digest):
            return None
        return row

    def list(self) -> list[TokenRow]:
        """Every token record (hashes only), oldest first."""
        with self.session() as s:
            return list(s.scalars(select(TokenRow).order_by(TokenRow.created_at)))

    def revoke(self, token_id: str) -> TokenRow:
        """Revoke a token by its id; it is refused from the next request on. Idempotent."""
        with self.session() as s:
            row = get_or_not_found(s, TokenRow, token_id, "token")
            if row.revoked_at is None:
                row.revoked_at = utcnow()
                s.commit()
            return row

    def count_admin(self) -> int:
        with self.session() as s:
            return int(
                s.scalar(select(func.count()).where(TokenRow.scope == "admin", TokenRow.revoked_at.is_(None))) or 0
            )
