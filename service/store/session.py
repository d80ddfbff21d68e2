"""Engines and sessions for SQLite (embedded default) and PostgreSQL.

SQLite engines get: the parent folder of the database file created, foreign keys enforced,
WAL journal (readers do not block the writer), ``synchronous=NORMAL`` and a 30 s busy
timeout (a second writer waits for the first instead of failing). The sqlite3 driver's
default transaction handling is kept (a transaction begins at the first write), so a
conditional ``UPDATE`` is the first statement of its transaction and waits for, then sees,
any concurrent writer's commit. PostgreSQL engines use psycopg 3 and ``pool_pre_ping``, or, with ``ping_idle_s`` (the API's
engine, ``DFSM_DB_PING_IDLE_S``), ping only connections that sat idle that long.

Sessions never expire objects on commit (API responses are built after the commit).
:func:`make_read_session_factory` gives sessions for read-only work (the API's GET routes)
on the same pool in autocommit mode: no ``BEGIN`` and ``ROLLBACK`` round trips around their
queries. Each statement then sees the data committed when it starts, which is what a
``READ COMMITTED`` transaction (PostgreSQL's default) gives each statement anyway.
"""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from .settings import normalize_database_url

__all__ = ["make_engine", "make_session_factory", "make_read_session_factory", "session_scope", "redact_url",
           "SQLITE_BUSY_TIMEOUT_S"]

#: Seconds a SQLite connection waits for another writer before "database is locked".
SQLITE_BUSY_TIMEOUT_S = 30.0


def redact_url(url: str) -> str:
    """``url`` with its password hidden, for messages and logs."""
    try:
        return make_url(normalize_database_url(url)).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - a malformed URL is still worth naming
        return "<unparsable database URL>"


def _sqlite_pragmas(dbapi_connection: Any, connection_record: Any) -> None:
    cur = dbapi_connection.cursor()
    try:
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(SQLITE_BUSY_TIMEOUT_S * 1000)}")
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
    finally:
        cur.close()


def make_engine(url: str, **kwargs: Any) -> Engine:
    """Create an engine for ``url`` (see the module docstring for what is configured).

    Parameters
    ----------
    url : str
        SQLAlchemy URL; ``postgresql://`` is taken as psycopg 3. For a SQLite file the
        parent folder is created.
    **kwargs
        Passed to :func:`sqlalchemy.create_engine` (e.g. ``poolclass``, ``echo``).

    Raises
    ------
    sqlalchemy.exc.ArgumentError
        ``url`` is not a database URL.
    """
    u = make_url(normalize_database_url(url))
    if u.get_backend_name() == "sqlite":
        database = u.database or ""
        if database and database != ":memory:" and not database.startswith("file:"):
            Path(database).expanduser().parent.mkdir(parents=True, exist_ok=True)
        connect_args = dict(kwargs.pop("connect_args", {}))
        connect_args.setdefault("timeout", SQLITE_BUSY_TIMEOUT_S)
        connect_args.setdefault("check_same_thread", False)
        engine = create_engine(u, connect_args=connect_args, **kwargs)
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    ping_idle_s = kwargs.pop("ping_idle_s", None)
    if ping_idle_s is None or float(ping_idle_s) <= 0:
        kwargs.setdefault("pool_pre_ping", True)
        return create_engine(u, **kwargs)
    engine = create_engine(u, **kwargs)
    _ping_when_idle(engine, float(ping_idle_s))
    return engine


def _ping_when_idle(engine: Engine, idle_s: float) -> None:
    """Ping a pooled connection at checkout only when it was idle more than ``idle_s`` seconds.

    ``pool_pre_ping`` costs a ``SELECT 1`` round trip at every checkout: for an API poll, one
    of its two or three round trips. A connection in steady use has just proved itself; one
    that sat in the pool may have been closed by the server (restart, idle timeout) and is
    pinged first. A dead one raises :class:`~sqlalchemy.exc.DisconnectionError`, on which the
    pool discards it and checks out another (SQLAlchemy's "pessimistic disconnect handling"
    with a custom check). A server restart may still fail the first request on a connection
    used within ``idle_s``: SQLAlchemy then sees the disconnect and replaces the whole pool.
    """
    import time

    from sqlalchemy import exc

    @event.listens_for(engine, "checkin")
    def _returned(dbapi_connection: Any, connection_record: Any) -> None:
        connection_record.info["dfsm_idle_since"] = time.monotonic()

    @event.listens_for(engine, "checkout")
    def _checked_out(dbapi_connection: Any, connection_record: Any, connection_proxy: Any) -> None:
        since = connection_record.info.get("dfsm_idle_since")
        if since is None or time.monotonic() - since <= idle_s:
            return  # new (just connected) or recently used
        try:
            engine.dialect.do_ping(dbapi_connection)
        except Exception as e:  # noqa: BLE001 - any failure: use another connection
            raise exc.DisconnectionError(f"pooled connection idle {time.monotonic() - since:.0f} s is dead") from e


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """A session factory bound to ``engine`` that does not expire objects on commit."""
    return sessionmaker(bind=engine, expire_on_commit=False, autoflush=True)


def make_read_session_factory(engine: Engine) -> sessionmaker[Session]:
    """Sessions for read-only work on ``engine``'s pool, in autocommit mode (see the module
    docstring). Never write with them: every statement would commit on its own."""
    return sessionmaker(bind=engine.execution_options(isolation_level="AUTOCOMMIT"), expire_on_commit=False,
                        autoflush=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One unit of work: commit on success, roll back on any exception, always close."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()
