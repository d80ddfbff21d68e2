"""The repository of teams and API keys (:mod:`service.store.repository`)."""
from __future__ import annotations

import logging
from typing import Optional

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..auth import generate_api_key, hash_api_key, key_prefix, looks_like_key
from ..models import ApiKey, Team
from ..types import utcnow
from ._base import Conflict, InvalidKey, NotFound, _SQL_KEY_TEAM, _check_id, _conditional_update, _reload

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- teams and keys
def create_team(session: Session, name: str) -> Team:
    """Create a team.

    Raises
    ------
    ValueError
        ``name`` is empty or longer than 100 characters.
    Conflict
        A team with this name exists.
    """
    name = (name or "").strip()
    if not 1 <= len(name) <= 100:
        raise ValueError(f"team name must have 1 to 100 characters; got {len(name)}")
    if session.scalar(select(Team.id).where(Team.name == name)) is not None:
        raise Conflict(f"a team named {name!r} already exists")
    team = Team(name=name)
    session.add(team)
    session.flush()
    return team


def get_team(session: Session, team_id: int) -> Team:
    """The team with this id. Raises :class:`NotFound` ("Team not found")."""
    team = session.get(Team, team_id)
    if team is None:
        raise NotFound("Team not found")
    return team


def get_team_by_name(session: Session, name: str) -> Team:
    """The team with this name. Raises :class:`NotFound` ("Team not found")."""
    team = session.scalar(select(Team).where(Team.name == name.strip()))
    if team is None:
        raise NotFound("Team not found")
    return team


def list_teams(session: Session) -> list[Team]:
    """Every team, by id (an administrator's view; nothing else is team-crossing)."""
    return list(session.scalars(select(Team).order_by(Team.id)))


def create_api_key(session: Session, team_id: int, pepper: bytes, label: Optional[str] = None) -> tuple[ApiKey, str]:
    """Issue a new key for a team; return the row and the key (shown once, never stored).

    Raises
    ------
    NotFound
        No such team ("Team not found").
    """
    get_team(session, team_id)
    key = generate_api_key()
    row = ApiKey(team_id=team_id, key_hash=hash_api_key(key, pepper), prefix=key_prefix(key), label=label)
    session.add(row)
    session.flush()
    return row, key


def list_api_keys(session: Session, team_id: int) -> list[ApiKey]:
    """The team's keys (hashes and prefixes only), oldest first."""
    return list(session.scalars(select(ApiKey).where(ApiKey.team_id == team_id).order_by(ApiKey.id)))


def revoke_api_key(session: Session, team_id: int, key_id: int) -> ApiKey:
    """Revoke one of the team's keys (idempotent: revoking again keeps the first time).

    Raises
    ------
    NotFound
        No such key in this team ("API key not found").
    """
    _check_id(key_id, "API key not found")
    row = session.scalar(select(ApiKey).where(ApiKey.id == key_id, ApiKey.team_id == team_id))
    if row is None:
        raise NotFound("API key not found")
    _conditional_update(session, ApiKey, [ApiKey.id == key_id, ApiKey.revoked_at.is_(None)], {"revoked_at": utcnow()})
    return _reload(session, ApiKey, key_id)  # type: ignore[return-value]


def authenticate_key(session: Session, key: str, pepper: bytes) -> Team:
    """The team a presented API key belongs to.

    Raises
    ------
    InvalidKey
        Malformed, unknown or revoked key (one exception for all three, on purpose).
    """
    if not key or not looks_like_key(key):
        raise InvalidKey("malformed API key")
    team = session.scalar(_SQL_KEY_TEAM, {"key_hash": hash_api_key(key, pepper)})
    if team is None:
        raise InvalidKey("unknown or revoked API key")
    return team
