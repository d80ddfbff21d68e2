"""FastAPI dependencies, as typed aliases (``SessionDep``, ``CurrentTeam``, ...).

The app keeps its singletons on ``app.state`` (set by :func:`service.app.create_app`):
``settings``, ``db`` (:class:`Database`: engine and session factory) and ``artifacts``
(:class:`~service.store.artifacts.ArtifactStore`). Route handlers commit explicitly; the session
dependency rolls back whatever was not committed and closes the session.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Iterator, Optional

from fastapi import Depends, HTTPException, Path, Query, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from .store.artifacts import ArtifactStore
from .store.auth import UNAUTHORIZED_DETAIL
from .store.settings import Settings
from .store import repository as repo
from .store.models import Team
from .schemas.common import INT32_MAX

__all__ = [
    "Database",
    "KeyCache",
    "Pagination",
    "get_settings_dep",
    "get_database",
    "get_session",
    "get_artifacts",
    "current_team",
    "SettingsDep",
    "DatabaseDep",
    "SessionDep",
    "ArtifactsDep",
    "CurrentTeam",
    "PaginationDep",
    "IdPath",
    "IdQuery",
    "INT32_MAX",
]

#: A row id in a path (``/studies/{study_id}``): 1 .. 2**31 - 1 (the id columns' range); any
#: other integer is a 422 naming the parameter, never a query.
IdPath = Annotated[int, Path(ge=1, le=INT32_MAX, description="A row id (1 .. 2147483647).")]
#: An optional row id in a query (``?study_id=``), same range.
IdQuery = Annotated[Optional[int], Query(ge=1, le=INT32_MAX, description="A row id (1 .. 2147483647).")]


@dataclass
class Database:
    """The engine and session factory of one app."""

    engine: Engine
    sessions: sessionmaker[Session]


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


def get_database(request: Request) -> Database:
    return request.app.state.db


def get_session(db: Annotated[Database, Depends(get_database)]) -> Iterator[Session]:
    """One session per request; uncommitted work is rolled back at the end."""
    session = db.sessions()
    try:
        yield session
    finally:
        session.rollback()
        session.close()


def get_artifacts(request: Request) -> ArtifactStore:
    return request.app.state.artifacts


_bearer = HTTPBearer(auto_error=False, description="A team API key: `Authorization: Bearer dfsm_...`")


def _unauthorized() -> HTTPException:
    return HTTPException(status_code=status.HTTP_401_UNAUTHORIZED, detail=UNAUTHORIZED_DETAIL,
                         headers={"WWW-Authenticate": "Bearer"})


def current_team(
    credentials: Annotated[Optional[HTTPAuthorizationCredentials], Depends(_bearer)],
    session: Annotated[Session, Depends(get_session)],
    settings: Annotated[Settings, Depends(get_settings_dep)],
    request: Request,
) -> Team:
    """The team of the request's API key; 401 with :data:`~service.store.auth.UNAUTHORIZED_DETAIL`
    when the header is missing, not ``Bearer``, or the key is unknown or revoked.

    Without the header, a GET/HEAD request may carry the dashboard's signed session cookie
    instead (:mod:`service.ui.session`)."""
    if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
        if request is not None and request.method in ("GET", "HEAD"):
            from .ui.session import COOKIE, team_of_cookie

            team = team_of_cookie(request.cookies.get(COOKIE), session, settings.pepper())
            if team is not None:
                return team
        raise _unauthorized()
    key = credentials.credentials.strip()
    cache = getattr(request.app.state, "key_cache", None) if request is not None else None
    if cache is not None:
        team = cache.get(key, session)
        if team is not None:
            return team
    try:
        team = repo.authenticate_key(session, key, settings.pepper())
    except repo.InvalidKey:
        raise _unauthorized() from None
    if cache is not None:
        cache.put(key, team)
    return team


class KeyCache:
    """Which team an API key belongs to, remembered for ``ttl`` seconds by one API process
    (``DFSM_KEY_CACHE_S``): a poll then needs no key lookup, one database round trip fewer.

    Only keys that authenticated are remembered (an unknown key is looked up every time), by
    their SHA-256 (the key itself is not kept), at most ``max_entries`` at once. The team is
    kept as a detached snapshot and merged into each request's session without a query
    (:meth:`Session.merge` with ``load=False``), so no two requests share an instance.
    Revoking a key over the API forgets every remembered key of that process at once
    (:meth:`clear`); another API process, or ``dfsm key revoke`` from the command line, is
    heeded within ``ttl`` seconds.
    """

    def __init__(self, ttl: float, max_entries: int = 10_000) -> None:
        import threading

        self.ttl, self.max_entries = float(ttl), int(max_entries)
        self._entries: dict[bytes, tuple[float, Team]] = {}
        self._lock = threading.Lock()

    @staticmethod
    def _digest(key: str) -> bytes:
        import hashlib

        return hashlib.sha256(key.encode("utf-8", "surrogatepass")).digest()

    def get(self, key: str, session: Session) -> Optional[Team]:
        import time

        entry = self._entries.get(self._digest(key))
        if entry is None or entry[0] < time.monotonic():
            return None
        return session.merge(entry[1], load=False)

    def put(self, key: str, team: Team) -> None:
        import time

        from sqlalchemy.orm import make_transient_to_detached

        snapshot = Team(id=team.id, name=team.name, created_at=team.created_at)
        make_transient_to_detached(snapshot)
        with self._lock:
            if len(self._entries) >= self.max_entries:
                self._entries.clear()
            self._entries[self._digest(key)] = (time.monotonic() + self.ttl, snapshot)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


@dataclass(frozen=True)
class Pagination:
    offset: int
    limit: int


def pagination(
    offset: Annotated[int, Query(ge=0, le=INT32_MAX, description="Rows to skip.")] = 0,
    limit: Annotated[int, Query(ge=1, le=repo.MAX_PAGE, description="Rows to return (at most 1000).")] = 100,
) -> Pagination:
    return Pagination(offset=offset, limit=limit)


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
DatabaseDep = Annotated[Database, Depends(get_database)]
SessionDep = Annotated[Session, Depends(get_session)]
ArtifactsDep = Annotated[ArtifactStore, Depends(get_artifacts)]
CurrentTeam = Annotated[Team, Depends(current_team)]
PaginationDep = Annotated[Pagination, Depends(pagination)]
