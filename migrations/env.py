"""Alembic environment of the service database.

Where the database comes from, in order:

1. a connection handed over in ``config.attributes["connection"]`` (what
   :func:`service.store.schema.upgrade` and the tests do; the caller owns the transaction);
2. ``sqlalchemy.url`` of the Alembic config (``alembic_config(url)`` or an ini file);
3. the service settings (``DFSM_DATABASE_URL`` / ``DATABASE_URL``, or the embedded default).

SQLite runs in batch mode (``render_as_batch``) so that later migrations can alter columns.
"""
from __future__ import annotations

from logging.config import fileConfig

from alembic import context
from sqlalchemy.pool import NullPool

from service.store.models import Base

config = context.config
target_metadata = Base.metadata

if config.config_file_name is not None and config.attributes.get("configure_logger", True):
    fileConfig(config.config_file_name, disable_existing_loggers=False)


def _url() -> str:
    from service.store.settings import Settings, normalize_database_url

    url = config.get_main_option("sqlalchemy.url")
    if url:
        return normalize_database_url(url)

    return Settings().database_url


def _configure(**kw) -> None:
    context.configure(
        target_metadata=target_metadata,
        compare_type=True,
        **kw,
    )


def run_migrations_offline() -> None:
    """Emit SQL to stdout (``alembic upgrade head --sql``)."""
    url = _url()
    _configure(url=url, literal_binds=True, dialect_opts={"paramstyle": "named"},
               render_as_batch=url.startswith("sqlite"))
    with context.begin_transaction():
        context.run_migrations()


def _run_on(connection) -> None:
    _configure(connection=connection, render_as_batch=connection.dialect.name == "sqlite")
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run_on(connection)
        return
    from service.store.session import make_engine

    engine = make_engine(_url(), poolclass=NullPool)
    try:
        with engine.connect() as connection:
            _run_on(connection)
            connection.commit()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
