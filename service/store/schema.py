"""The schema is made and changed only by the Alembic migrations shipped in ``migrations/``.

Alembic is configured programmatically (:func:`alembic_config`): the script location is the
installed ``migrations`` package, so ``dfsm db upgrade`` works from any folder and without an
``alembic.ini``. (``migrations/alembic.ini`` exists for developers who want the ``alembic``
command: ``alembic -c migrations/alembic.ini revision --autogenerate -m "..."``.)

:func:`check_schema` is what the API and ``dfsm serve`` call before serving: an empty
database or one whose revision is not the head of the shipped migrations is refused with a
:class:`SchemaError` that names the command to run (:data:`UPGRADE_COMMAND`). Nothing here,
nor anywhere in the service, calls ``metadata.create_all``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine
from sqlalchemy.pool import NullPool

from .settings import normalize_database_url
from .session import make_engine

__all__ = [
    "UPGRADE_COMMAND",
    "SchemaError",
    "SchemaStatus",
    "alembic_config",
    "head_revisions",
    "schema_status",
    "check_schema",
    "upgrade",
    "downgrade",
]

#: The command named by every "schema out of date" message.
UPGRADE_COMMAND = "dfsm db upgrade"


class SchemaError(RuntimeError):
    """The database schema is missing or not at the head of the shipped migrations."""


def _script_location() -> str:
    import migrations

    # A regular package normally; a namespace package under an editable install made before
    # migrations/__init__.py existed: take the folder that holds env.py either way.
    for entry in getattr(migrations, "__path__", []):
        if (Path(entry) / "env.py").is_file():
            return str(Path(entry).resolve())
    raise SchemaError("the migrations package has no env.py: the installation is incomplete")


def alembic_config(url: Optional[str] = None, connection: Optional[Connection] = None) -> Config:
    """An Alembic :class:`~alembic.config.Config` for the shipped migrations.

    Parameters
    ----------
    url : str, optional
        Database to migrate; without it (and without ``connection``) ``env.py`` uses the
        service settings (``DFSM_DATABASE_URL`` / ``DATABASE_URL``).
    connection : sqlalchemy.Connection, optional
        Run on this connection (inside the caller's transaction) instead of a new engine.
    """
    cfg = Config()
    cfg.set_main_option("script_location", _script_location())
    cfg.set_main_option("path_separator", "os")
    if url is not None:
        # ConfigParser interpolates '%': escape it (URL-encoded passwords contain it).
        cfg.set_main_option("sqlalchemy.url", normalize_database_url(url).replace("%", "%%"))
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


def head_revisions() -> tuple[str, ...]:
    """Head revision(s) of the shipped migrations (one, unless branches were merged badly)."""
    return tuple(sorted(ScriptDirectory.from_config(alembic_config()).get_heads()))


@dataclass(frozen=True)
class SchemaStatus:
    """Where a database is relative to the shipped migrations."""

    current: tuple[str, ...]
    heads: tuple[str, ...]

    @property
    def at_head(self) -> bool:
        return bool(self.current) and set(self.current) == set(self.heads)

    @property
    def empty(self) -> bool:
        return not self.current


def schema_status(engine: Engine) -> SchemaStatus:
    """Read the database's Alembic revision (no revision table means an empty schema)."""
    with engine.connect() as conn:
        current = MigrationContext.configure(conn).get_current_heads()
    return SchemaStatus(current=tuple(sorted(current)), heads=head_revisions())


def check_schema(engine: Engine) -> SchemaStatus:
    """Return the status if the schema is at head.

    Raises
    ------
    SchemaError
        No schema, or a revision other than the head; the message names the database and
        :data:`UPGRADE_COMMAND`.
    sqlalchemy.exc.OperationalError
        The database is not reachable.
    """
    status = schema_status(engine)
    where = engine.url.render_as_string(hide_password=True)
    if status.empty:
        raise SchemaError(
            f"the database {where} has no schema; create it with `{UPGRADE_COMMAND}` "
            f"(same DFSM_DATABASE_URL), then start again"
        )
    if not status.at_head:
        script = ScriptDirectory.from_config(alembic_config())
        known = {rev.revision for rev in script.walk_revisions()}
        unknown = [r for r in status.current if r not in known]
        if unknown:
            raise SchemaError(
                f"the database {where} is at revision {', '.join(unknown)}, which this version of the "
                f"service does not know (it expects {', '.join(status.heads)}): the database was migrated "
                f"by a newer version; upgrade the service, or downgrade the database with that version"
            )
        raise SchemaError(
            f"the database {where} schema is out of date (revision {', '.join(status.current)}, "
            f"this version needs {', '.join(status.heads)}); run `{UPGRADE_COMMAND}`, then start again"
        )
    return status


def _run(fn, url: str, revision: str) -> None:
    engine = make_engine(url, poolclass=NullPool)
    try:
        with engine.begin() as conn:
            fn(alembic_config(url, connection=conn), revision)
    finally:
        engine.dispose()


def upgrade(url: str, revision: str = "head") -> None:
    """Migrate the database at ``url`` up to ``revision`` (default: the head)."""
    _run(command.upgrade, url, revision)


def downgrade(url: str, revision: str = "base") -> None:
    """Migrate the database at ``url`` down to ``revision`` (default: empty)."""
    _run(command.downgrade, url, revision)
