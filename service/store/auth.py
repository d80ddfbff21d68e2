"""Team API keys: generation and hashing (standard library only).

A key looks like ``dfsm_<43 url-safe characters>`` (256 random bits). The database keeps
only ``HMAC-SHA256(pepper, key)`` in hex (:func:`hash_api_key`) and the first
:data:`PREFIX_LENGTH` characters for display; the key is shown once, when it is created. The
pepper (``DFSM_API_KEY_PEPPER``) lives in the server's configuration, never in the database,
so a copy of the database alone cannot be used to test guessed keys. Because keys are long
and random, the hash is looked up directly (no per-key salt is needed).

The HTTP side (``Authorization: Bearer <key>``) is :func:`service.deps.current_team`.
"""
from __future__ import annotations

import hashlib
import hmac
import secrets

__all__ = ["KEY_PREFIX", "PREFIX_LENGTH", "UNAUTHORIZED_DETAIL", "generate_api_key", "hash_api_key", "key_prefix"]

#: Every key starts with this (so a leaked key is recognizable by secret scanners).
KEY_PREFIX = "dfsm_"
#: Characters of a key kept for display ("dfsm_ab12cd34").
PREFIX_LENGTH = 13
#: The one ``detail`` of every 401 response.
UNAUTHORIZED_DETAIL = "Invalid or missing API key"


def generate_api_key() -> str:
    """A new random API key (``dfsm_`` + 43 url-safe characters, 256 bits)."""
    return KEY_PREFIX + secrets.token_urlsafe(32)


def hash_api_key(key: str, pepper: bytes) -> str:
    """HMAC-SHA256 of ``key`` with the server's ``pepper``, as 64 hex characters."""
    return hmac.new(pepper, key.encode("utf-8"), hashlib.sha256).hexdigest()


def key_prefix(key: str) -> str:
    """The displayable start of ``key``."""
    return key[:PREFIX_LENGTH]


def looks_like_key(key: str) -> bool:
    """Cheap syntactic check before any database work."""
    return key.startswith(KEY_PREFIX) and 20 <= len(key) <= 200 and key.isascii()
