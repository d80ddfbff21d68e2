"""Fixtures of the integration tests: real SQLite and real PostgreSQL, schemas made by the
migrations (never ``create_all``), one clean database state per test.

Backends
--------
``backend`` is parametrized over ``sqlite`` and ``postgresql``: every test that uses a
database fixture runs on both. SQLite is a file in a temporary folder. PostgreSQL is the
server at ``$DFSM_TEST_POSTGRES_URL`` (default ``postgresql+psycopg://postgres@127.0.0.1:5432/postgres``,
an administrative connection): one fresh database ``dfsm_test_<random>`` per test session,
dropped at the end, plus fresh ones for the migration tests. When the server is not
reachable the PostgreSQL tests FAIL (they never skip) and say how to start it.

Fixtures for other test modules
-------------------------------
``backend``          "sqlite" | "postgresql"
``db_url``           URL of a migrated database, emptied before the test
``engine``           engine on it (session-wide)
``sessions``         session factory on it (tables emptied before the test)
``fresh_db_url``     factory: a new, *empty* database URL of the current backend
``settings``         :class:`~service.store.settings.Settings` on ``db_url`` with a private artifact folder
``client``           FastAPI ``TestClient`` on ``create_app(settings)``
``make_team``        factory: ``make_team("acme") -> TeamKey(id, name, key, headers)``
"""
from __future__ import annotations

import os
import uuid
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.pool import NullPool

from service.store.settings import Settings
from service.store import repository as repo
from service.store.models import Base
from service.store.schema import upgrade
from service.store.session import make_engine, make_session_factory, session_scope

PG_ADMIN_URL = os.environ.get("DFSM_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
PG_START_HINT = "pg_ctlcluster --skip-systemctl-redirect $(ls /etc/postgresql) main start"
TEST_PEPPER = "integration-test-pepper"

# starlette's TestClient warns, once at import, that httpx is deprecated in favour of httpx2
# (not installed here): import it now with that warning silenced.
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import fastapi.testclient  # noqa: F401


class PostgresServer:
    """Creates and drops throw-away databases on one PostgreSQL server."""

    def __init__(self, admin_url: str):
        self.admin_url = make_url(admin_url)
        self.created: list[str] = []
        self._admin = create_engine(self.admin_url, isolation_level="AUTOCOMMIT", poolclass=NullPool,
                                    connect_args={"connect_timeout": 5})

    def check(self) -> None:
        with self._admin.connect() as conn:
            conn.execute(text("SELECT 1"))

    def create(self, tag: str = "") -> str:
        name = f"dfsm_test_{tag}{uuid.uuid4().hex[:10]}"
        with self._admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        self.created.append(name)
        return self.admin_url.set(database=name).render_as_string(hide_password=False)

    def drop_all(self) -> None:
        with self._admin.connect() as conn:
            for name in self.created:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        self.created.clear()
        self._admin.dispose()


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PostgresServer]:
    server = PostgresServer(PG_ADMIN_URL)
    problem = None
    try:
        server.check()
    except OperationalError as exc:
        problem = str(exc.orig).strip()
    if problem is not None:
        pytest.fail(
            f"PostgreSQL is not reachable at {server.admin_url.render_as_string(hide_password=True)}: {problem}\n"
            f"The integration tests run on PostgreSQL as well as SQLite (they fail, never skip); start it with\n"
            f"    {PG_START_HINT}\nor point DFSM_TEST_POSTGRES_URL at an administrative connection "
            f"(a user allowed to CREATE DATABASE).",
            pytrace=False,
        )
    yield server
    server.drop_all()


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def backend(request) -> str:
    return request.param


@pytest.fixture
def fresh_db_url(backend, request, tmp_path) -> Callable[[], str]:
    """Factory of new empty databases of the current backend (dropped at the end of the session)."""
    counter = iter(range(1000))

    def make() -> str:
        if backend == "sqlite":
            return f"sqlite:///{tmp_path / f'fresh{next(counter)}.db'}"
        return request.getfixturevalue("pg_server").create("m")

    return make


@pytest.fixture(scope="session")
def _migrated_url(backend, request, tmp_path_factory) -> str:
    if backend == "sqlite":
        url = f"sqlite:///{tmp_path_factory.mktemp('sqlite') / 'dfsm.db'}"
    else:
        url = request.getfixturevalue("pg_server").create()
    upgrade(url)
    return url


@pytest.fixture(scope="session")
def engine(_migrated_url):
    eng = make_engine(_migrated_url)
    yield eng
    eng.dispose()


def _empty_tables(engine) -> None:
    tables = [t.name for t in reversed(Base.metadata.sorted_tables)]
    with engine.begin() as conn:
        if engine.dialect.name == "postgresql":
            # a leaked open transaction would make TRUNCATE wait forever: fail instead
            conn.execute(text("SET LOCAL lock_timeout = '10s'"))
            conn.execute(text(f"TRUNCATE {', '.join(tables)} RESTART IDENTITY CASCADE"))
        else:
            for name in tables:
                conn.execute(text(f"DELETE FROM {name}"))


@pytest.fixture
def db_url(_migrated_url, engine) -> str:
    _empty_tables(engine)
    return _migrated_url


@pytest.fixture
def sessions(db_url, engine):
    return make_session_factory(engine)


@pytest.fixture
def settings(db_url, tmp_path) -> Settings:
    return Settings(database_url=db_url, artifact_dir=tmp_path / "artifacts", api_key_pepper=TEST_PEPPER,
                    env="test", redis_url=None)


@pytest.fixture
def client(settings):
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(settings)) as c:
        yield c


@dataclass(frozen=True)
class TeamKey:
    id: int
    name: str
    key: str

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.key}"}


@pytest.fixture
def make_team(sessions) -> Callable[[str], TeamKey]:
    def make(name: str) -> TeamKey:
        with session_scope(sessions) as s:
            team = repo.create_team(s, name)
            _, key = repo.create_api_key(s, team.id, TEST_PEPPER.encode())
            return TeamKey(team.id, team.name, key)

    return make


def row_counts(engine, *tables: str) -> dict[str, int]:
    """``{table: number of rows}`` for assertions that nothing was stored."""
    with engine.connect() as conn:
        return {t: conn.execute(text(f"SELECT count(*) FROM {t}")).scalar_one() for t in tables}


def stored_files(root: Path) -> list[Path]:
    """Every file under an artifact folder, staging included (must be empty after a refusal)."""
    return sorted(p for p in Path(root).rglob("*") if p.is_file()) if Path(root).exists() else []


def problem(r) -> dict:
    """``{"detail": ...}`` of an error response, after checking it is RFC 9457 problem details
    (media type, ``type``, ``title``, ``status`` equal to the response's code)."""
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers["content-type"]
    body = r.json()
    assert body["type"] == "about:blank" and body["status"] == r.status_code and body["title"], body
    assert isinstance(body["detail"], str), body
    return {"detail": body["detail"]}
