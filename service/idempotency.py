"""``Idempotency-Key`` on the creating requests: a retried request returns what the first created.

``POST /v1/studies``, ``POST /v1/models``, ``POST /v1/datasets`` and
``POST /v1/hf-requests/{id}/results`` accept an ``Idempotency-Key`` header (1-200 printable
ASCII characters, e.g. a UUID the client makes per logical request). The first request with a
key stores ``(team, operation, key) -> SHA-256 of the request, id created`` in the same
transaction as what it creates (table ``idempotency_keys``, migration 0003). A later request
of the team with the same key and operation:

- with the same request (same JSON body, or the same form fields and file contents): nothing
  new is created; the answer is the first request's resource as it is now, with the first
  request's status code and the header ``Idempotent-Replayed: true``;
- with another request: 422 naming the field ``Idempotency-Key`` (a key names one request).

Two concurrent requests with one key: one inserts the key, the other's insert fails on the
unique constraint, it rolls back whatever it created and answers as a retry. Keys are per team
(another team's key of the same value is unrelated) and kept as long as the resource.
"""
from __future__ import annotations

import hashlib
import json
from typing import Annotated, Any, Optional

from fastapi import Header, HTTPException
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from .store.models import IdempotencyKey

__all__ = ["HEADER", "REPLAYED_HEADER", "IdempotencyKeyHeader", "check_key", "request_hash", "lookup", "remember",
           "KeyReused"]

HEADER = "Idempotency-Key"
REPLAYED_HEADER = "Idempotent-Replayed"
MAX_KEY = 200

#: The optional ``Idempotency-Key`` header of a creating route.
IdempotencyKeyHeader = Annotated[Optional[str], Header(
    alias=HEADER, max_length=MAX_KEY,
    description="Makes the request safe to retry: a second request of the team with the same key and the same "
                "content returns what the first one created (`Idempotent-Replayed: true`) instead of creating it "
                "again; the same key with other content is a 422. 1-200 printable ASCII characters (a UUID).")]


class KeyReused(HTTPException):
    """422: the key was used before with another request."""

    def __init__(self, scope: str) -> None:
        super().__init__(status_code=422, detail=f"{HEADER}: this key was already used for another {scope} "
                                                 "request (different content); use a new key per request")
        self.field = HEADER


def check_key(key: Optional[str]) -> Optional[str]:
    """The key, stripped; None when absent; 422 naming the header when it is not 1-200
    printable ASCII characters."""
    if key is None:
        return None
    k = key.strip()
    if not k or len(k) > MAX_KEY or not all(32 < ord(c) < 127 for c in k):
        exc = HTTPException(status_code=422, detail=f"{HEADER}: must be 1-{MAX_KEY} printable ASCII characters "
                                                    "without spaces")
        exc.field = HEADER  # type: ignore[attr-defined]
        raise exc
    return k


def request_hash(content: Any) -> str:
    """SHA-256 of ``content`` as canonical JSON (sorted keys)."""
    data = json.dumps(content, sort_keys=True, separators=(",", ":"), default=str, allow_nan=True)
    return hashlib.sha256(data.encode("utf-8")).hexdigest()


def lookup(session: Session, team_id: int, scope: str, key: str, req_hash: str) -> Optional[int]:
    """The id the key's first request created, or None for a new key.

    Raises
    ------
    KeyReused
        The key was used with a request of another content.
    """
    row = session.scalar(select(IdempotencyKey).where(IdempotencyKey.team_id == team_id,
                                                      IdempotencyKey.scope == scope, IdempotencyKey.key == key))
    if row is None:
        return None
    if row.request_hash != req_hash:
        raise KeyReused(scope)
    return int(row.resource_id)


def exists(session: Session, team_id: int, scope: str, key: str) -> bool:
    return session.scalar(select(IdempotencyKey.id).where(
        IdempotencyKey.team_id == team_id, IdempotencyKey.scope == scope, IdempotencyKey.key == key)) is not None


def remember(session: Session, team_id: int, scope: str, key: str, req_hash: str, resource_id: int) -> bool:
    """Store the key with what its request created (in the caller's transaction, flushed now).
    False when a concurrent request stored the same key first: the transaction is then rolled
    back (nothing of this request stays) and the caller answers with :func:`lookup`."""
    session.add(IdempotencyKey(team_id=team_id, scope=scope, key=key, request_hash=req_hash,
                               resource_id=int(resource_id)))
    try:
        session.flush()
    except IntegrityError:
        session.rollback()  # what this request created goes too
        return False
    return True
