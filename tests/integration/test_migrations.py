"""Migrations on SQLite and PostgreSQL: empty -> head equals the models, head -> base is
empty again, and the app and the CLI refuse a schema that is not at head."""
from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect
from typer.testing import CliRunner

from service.store import schema
from service.store.models import Base
from service.store.schema import SchemaError, check_schema, downgrade, schema_status, upgrade
from service.store.session import make_engine

from .conftest import TEST_PEPPER


def _diff(engine) -> list:
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": True})
        return compare_metadata(ctx, Base.metadata)


def test_upgrade_from_empty_to_head_matches_the_models_and_downgrades_to_base(fresh_db_url):
    url = fresh_db_url()
    engine = make_engine(url)
    try:
        assert schema_status(engine).empty
        upgrade(url)
        status = check_schema(engine)
        assert status.at_head and status.current == schema.head_revisions() == ("0003",)
        assert _diff(engine) == [], "migrations 0001-0003 and the models disagree"
        assert set(inspect(engine).get_table_names()) == set(Base.metadata.tables) | {"alembic_version"}

        downgrade(url, "base")
        engine.dispose()
        assert inspect(engine).get_table_names() == ["alembic_version"]
        assert schema_status(engine).empty

        upgrade(url)  # and back up again
        assert _diff(engine) == []

        downgrade(url, "0002")  # one step: 0003 only adds the idempotency keys and evaluations.queued_at
        engine.dispose()
        assert schema_status(engine).current == ("0002",)
        assert "idempotency_keys" not in inspect(engine).get_table_names()
        assert "queued_at" not in {c["name"] for c in inspect(engine).get_columns("evaluations")}
        upgrade(url)
        assert _diff(engine) == []

        downgrade(url, "0001")  # two steps: 0002 only adds the HF requests' manifest and uploads
        engine.dispose()
        assert schema_status(engine).current == ("0001",)
        assert {c["name"] for c in inspect(engine).get_columns("hf_requests")}.isdisjoint(
            {"manifest", "uploads", "uploaded_at"})
        upgrade(url)
        assert _diff(engine) == []
    finally:
        engine.dispose()


def test_app_refuses_an_empty_schema(fresh_db_url, tmp_path):
    from service.app import create_app
    from service.store.settings import Settings

    url = fresh_db_url()
    settings = Settings(database_url=url, artifact_dir=tmp_path / "a", api_key_pepper=TEST_PEPPER, env="test")
    with pytest.raises(SchemaError) as info:
        create_app(settings)
    assert "has no schema" in str(info.value) and "`dfsm db upgrade`" in str(info.value)
    engine = make_engine(url)
    try:
        assert inspect(engine).get_table_names() == [], "the app must not create tables itself"
    finally:
        engine.dispose()


def test_app_refuses_an_out_of_date_or_unknown_schema(db_url, engine, tmp_path, monkeypatch):
    from service.app import create_app
    from service.store.settings import Settings

    settings = Settings(database_url=db_url, artifact_dir=tmp_path / "a", api_key_pepper=TEST_PEPPER, env="test")
    # a newer service version whose head is 0004: the database at 0003 is out of date
    monkeypatch.setattr(schema, "head_revisions", lambda: ("0004",))
    with pytest.raises(SchemaError) as info:
        create_app(settings)
    assert str(info.value).endswith("schema is out of date (revision 0003, this version needs 0004); "
                                    "run `dfsm db upgrade`, then start again")
    monkeypatch.undo()

    # a database migrated by a newer version than this one
    with engine.begin() as conn:
        conn.exec_driver_sql("UPDATE alembic_version SET version_num = '9999'")
    try:
        with pytest.raises(SchemaError, match="at revision 9999, which this version of the service does not know"):
            check_schema(engine)
    finally:
        with engine.begin() as conn:
            conn.exec_driver_sql("UPDATE alembic_version SET version_num = '0003'")


# ------------------------------------------------------------------ the CLI
@pytest.fixture
def cli(monkeypatch, tmp_path):
    """The ``dfsm`` app, run from a folder without any alembic.ini."""
    from service.cli import app

    work = tmp_path / "elsewhere"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("DFSM_API_KEY_PEPPER", TEST_PEPPER)
    monkeypatch.setenv("DFSM_ENV", "test")
    runner = CliRunner()

    def run(*args: str):
        return runner.invoke(app, list(args), catch_exceptions=False)

    return run


def test_cli_db_upgrade_team_create_and_serve(cli, fresh_db_url, monkeypatch, tmp_path):
    url = fresh_db_url()
    monkeypatch.setenv("DFSM_DATABASE_URL", url)
    monkeypatch.setenv("DFSM_ARTIFACT_DIR", str(tmp_path / "artifacts"))

    r = cli("serve", "--port", "0")
    assert r.exit_code == 2 and "has no schema" in r.output and "`dfsm db upgrade`" in r.output
    r = cli("team", "create", "acme")
    assert r.exit_code == 2 and "`dfsm db upgrade`" in r.output
    r = cli("db", "current")
    assert r.exit_code == 1 and "current: (empty)  head: 0003" in r.output

    r = cli("db", "upgrade")
    assert r.exit_code == 0, r.output
    assert "is at revision 0003" in r.output
    assert cli("db", "current").exit_code == 0
    monkeypatch.delenv("DFSM_REDIS_URL", raising=False)
    monkeypatch.delenv("REDIS_URL", raising=False)
    r = cli("serve", "--port", "0", "--workers", "2")  # studies would run in every API process
    assert r.exit_code == 2 and "--workers > 1 needs DFSM_REDIS_URL" in r.output, r.output

    r = cli("team", "create", "acme")
    assert r.exit_code == 0, r.output
    key = r.stdout.strip().splitlines()[-1]
    assert key.startswith("dfsm_") and len(key) > 40
    assert cli("team", "create", "acme").exit_code == 2
    r = cli("key", "create", "acme", "--label", "ci")
    assert r.exit_code == 0
    key2 = r.stdout.strip().splitlines()[-1]
    assert cli("key", "create", "nobody").exit_code == 2

    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.store.settings import Settings

    with TestClient(create_app(Settings())) as client:
        for k in (key, key2):
            me = client.get("/v1/teams/me", headers={"Authorization": f"Bearer {k}"})
            assert me.status_code == 200 and me.json()["name"] == "acme"

    r = cli("db", "downgrade", "base")
    assert r.exit_code == 0, r.output
    assert cli("db", "current").exit_code == 1
