"""``GET /v1/health``: database reachable and at the head schema, Redis reachable if configured.

Without a valid API key the answer says only ok or not ok: 200 ``{"status": "ok"}``, or 503
problem details ``{"detail": "not ok"}``. With a team's key it also shows the version, the
database dialect and schema revision and Redis (on 503 inside the problem's ``health``
member).
"""
from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse
from sqlalchemy.exc import SQLAlchemyError

from .. import __version__
from ..store.auth import looks_like_key
from ..store import repository as repo
from ..store.schema import head_revisions, schema_status
from ..deps import DatabaseDep, SettingsDep, _bearer
from ..problems import problem_response
from ..schemas.common import ErrorPublic
from ..schemas.health import DatabaseHealth, HealthPublic, RedisHealth

router = APIRouter(tags=["health"])


def _redis_health(url: str | None) -> RedisHealth:
    if not url:
        return RedisHealth(configured=False)
    try:
        import redis

        client = redis.Redis.from_url(url, socket_connect_timeout=2, socket_timeout=2)
        try:
            client.ping()
        finally:
            client.close()
        return RedisHealth(configured=True, ok=True)
    except Exception as exc:  # noqa: BLE001 - any failure is "not reachable", reported
        return RedisHealth(configured=True, ok=False, error=f"{type(exc).__name__}: {exc}")


def _authenticated(db, settings, credentials) -> bool:
    if credentials is None or credentials.scheme.lower() != "bearer" or not looks_like_key(credentials.credentials):
        return False
    try:
        with db.sessions() as s:
            repo.authenticate_key(s, credentials.credentials.strip(), settings.pepper())
        return True
    except (repo.InvalidKey, SQLAlchemyError):
        return False


@router.get("/health", response_model=HealthPublic,
            responses={503: {"model": ErrorPublic, "description": "Not ok: `detail` is `not ok`; with an API key "
                                                                 "the problem's `health` member is the report."}})
def health(db: DatabaseDep, settings: SettingsDep, credentials=Depends(_bearer)):
    """Service health; 200 when everything is usable, 503 when something is not. Without an API
    key only ok / not ok; with one, the full report."""
    head = ",".join(head_revisions())
    try:
        st = schema_status(db.engine)
        dbh = DatabaseHealth(ok=st.at_head, dialect=db.engine.dialect.name, revision=",".join(st.current) or None,
                             head=head, at_head=st.at_head,
                             error=None if st.at_head else "schema not at head: run `dfsm db upgrade`")
    except SQLAlchemyError as exc:
        dbh = DatabaseHealth(ok=False, dialect=db.engine.dialect.name, head=head, at_head=False,
                             error=f"database not reachable: {type(exc).__name__}")
    rh = _redis_health(settings.redis_url)
    ok = dbh.ok and (rh.ok is not False)
    full = _authenticated(db, settings, credentials)
    if ok:
        body = HealthPublic(status="ok", version=__version__, database=dbh, redis=rh) if full \
            else HealthPublic(status="ok")
        return JSONResponse(body.model_dump(mode="json", exclude_none=not full), status_code=200)
    extra = {"health": HealthPublic(status="degraded", version=__version__, database=dbh, redis=rh)
             .model_dump(mode="json")} if full else {}
    return problem_response(503, "not ok", **extra)
