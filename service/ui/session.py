"""The dashboard's login session: a signed cookie, no table.

``POST /ui/login`` with a team API key sets the cookie :data:`COOKIE` = ``itsdangerous``
signature (timestamped, :data:`MAX_AGE_S`) of ``{"k": <key id>, "h": <start of the key's hash>}``
with a secret derived from the server's API key pepper (so a copy of the database alone cannot
forge one, and changing the pepper logs everybody out). The cookie is ``HttpOnly``,
``SameSite=Strict``, ``Path=/`` and ``Secure`` on HTTPS. Every request re-reads the key's row:
revoking the key ends its sessions at once.

The cookie authenticates only **safe** requests (GET, HEAD) of the API: the dashboard reads
the same JSON as every client; anything that changes state still needs the
``Authorization: Bearer`` header (no cross-site request can act with the cookie).
"""
from __future__ import annotations

import hashlib
import hmac
from typing import Any, Optional

from sqlalchemy import select
from sqlalchemy.orm import Session

__all__ = ["COOKIE", "MAX_AGE_S", "make_cookie", "team_of_cookie", "SAFE_METHODS"]

COOKIE = "dfsm_session"
#: Lifetime of a dashboard login [s] (8 h).
MAX_AGE_S = 8 * 3600
SAFE_METHODS = ("GET", "HEAD")
_SALT = "dfsm-ui-session"


def _serializer(pepper: bytes):
    from itsdangerous import URLSafeTimedSerializer

    secret = hmac.new(pepper, b"dfsm dashboard session cookie", hashlib.sha256).hexdigest()
    return URLSafeTimedSerializer(secret, salt=_SALT)


def make_cookie(key_row: Any, pepper: bytes) -> str:
    """The signed cookie value for a session of ``key_row`` (an :class:`~service.store.models.ApiKey`)."""
    return _serializer(pepper).dumps({"k": int(key_row.id), "h": key_row.key_hash[:16]})


def team_of_cookie(value: Optional[str], session: Session, pepper: bytes):
    """The team of a valid, unexpired cookie whose key is not revoked; else ``None``."""
    from itsdangerous import BadSignature

    from ..store.models import ApiKey

    if not value or len(value) > 512:
        return None
    try:
        data = _serializer(pepper).loads(value, max_age=MAX_AGE_S)
        key_id, prefix = int(data["k"]), str(data["h"])
    except (BadSignature, KeyError, TypeError, ValueError):
        return None
    row = session.scalar(select(ApiKey).where(ApiKey.id == key_id, ApiKey.revoked_at.is_(None)))
    if row is None or not hmac.compare_digest(row.key_hash[:16], prefix):
        return None
    return row.team


def key_row_of(session: Session, key: str, pepper: bytes):
    """The non-revoked :class:`ApiKey` row of a presented key, or ``None``."""
    from ..store.auth import hash_api_key, looks_like_key
    from ..store.models import ApiKey

    key = (key or "").strip()
    if not looks_like_key(key):
        return None
    return session.scalar(select(ApiKey).where(ApiKey.key_hash == hash_api_key(key, pepper),
                                               ApiKey.revoked_at.is_(None)))
