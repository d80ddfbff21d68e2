"""The read routes' fast path, on SQLite AND PostgreSQL: same answers, fewer queries.

The GET routes of studies and evaluations authenticate and read in one worker thread with a
read-only (autocommit) session (``service.routes.studies.team_read``); the hot reads use
prebuilt statements, a poll of a study does not read its optimizer state, and a page that
tells its count runs no ``COUNT``. These tests pin what must not change (the 401s, revoked
keys refused at once, counts, the OpenAPI contract) and the query savings themselves.
"""
from __future__ import annotations

import contextlib
import re
import time

import pytest
from sqlalchemy import event

from service.store.settings import Settings
from service.store import repository as repo
from service.store.session import session_scope

from .conftest import TEST_PEPPER, problem

UNAUTHORIZED = {"detail": "Invalid or missing API key"}
SPEC = {
    "name": "reads", "kind": "controller", "fidelity": "multi",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18},
                  {"name": "zeta_pc", "lower": 0.6, "upper": 3.0, "x0": 2.2}],
    "objectives": ["del_t"], "constraints": [{"name": "overspeed_ratio", "upper": 1.25}],
    "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 120, "transient": 30},
}


def _seed(client, team_id: int, iterations: int = 5) -> tuple[int, int]:
    """A queued study of ``team_id`` with ``iterations`` iterations, one evaluation and a big state."""
    from service.orchestration.study_specs import normalize_spec

    with session_scope(client.app.state.db.sessions) as s:
        st = repo.create_study(s, team_id, "seeded", "controller", "multi", normalize_spec(SPEC))
        for i in range(iterations):
            repo.append_iteration(s, st.id, i, center={"omega_pc": 0.18 + i / 100}, radius=0.2, merit=float(i))
        ev, _ = repo.get_or_create_evaluation(s, team_id=team_id, content_key="r" * 64, fidelity="high",
                                              design_point={"omega_pc": 0.18}, load_case={"mean_wind": 14.0},
                                              backend="reference", backend_version="1", study_id=st.id)
        repo.put_evaluation_result(s, ev.id, "done", metrics={"del": 1.0})
        st.optimizer_state = {"format": 1, "rows": [ev.id], "history": [[0.5] * 50] * 40}
        return st.id, ev.id


@contextlib.contextmanager
def _statements(engine):
    """The SQL statements ``engine`` runs inside the block (a list, filled as they run)."""
    seen: list[str] = []

    def record(conn, cursor, statement, parameters, context, executemany):
        seen.append(statement)

    event.listen(engine, "before_cursor_execute", record)
    try:
        yield seen
    finally:
        event.remove(engine, "before_cursor_execute", record)


def _read_urls(sid: int, eid: int) -> list[str]:
    return [f"/v1/studies/{sid}", "/v1/studies", f"/v1/studies/{sid}/iterations?after=0",
            f"/v1/studies/{sid}/evaluations", f"/v1/studies/{sid}/optimum", f"/v1/studies/{sid}/pareto",
            "/v1/evaluations", f"/v1/evaluations/{eid}", f"/v1/evaluations/{eid}/timeseries"]


def test_read_routes_refuse_bad_and_revoked_keys_at_once(client, make_team, sessions):
    team = make_team("acme")
    sid, eid = _seed(client, team.id)
    extra = client.post("/v1/teams/me/keys", headers=team.headers, json={"label": "ci"}).json()
    extra_headers = {"Authorization": f"Bearer {extra['key']}"}
    assert client.get(f"/v1/studies/{sid}", headers=extra_headers).status_code == 200
    assert client.delete(f"/v1/teams/me/keys/{extra['id']}", headers=team.headers).status_code == 200
    bad = ({}, {"Authorization": "Basic dXNlcjpwYXNz"}, {"Authorization": "Bearer "},
           {"Authorization": "Bearer dfsm_wrongwrongwrongwrongwrongwrong"}, {"Authorization": f"Bearer {team.key}x"},
           extra_headers)
    for url in _read_urls(sid, eid):
        for headers in bad:
            r = client.get(url, headers=headers)
            assert (r.status_code, problem(r)) == (401, UNAUTHORIZED), (url, headers)
            assert r.headers["www-authenticate"] == "Bearer"
    assert client.get(f"/v1/studies/{sid}", headers=team.headers).status_code == 200


def test_page_counts_are_exact_with_or_without_a_count_query(client, make_team):
    team = make_team("acme")
    sid, _ = _seed(client, team.id, iterations=5)
    url = f"/v1/studies/{sid}/iterations"
    cases = {  # query -> (indices, count)
        "": ([0, 1, 2, 3, 4], 5),
        "?limit=2": ([0, 1], 5),
        "?limit=5": ([0, 1, 2, 3, 4], 5),
        "?offset=4&limit=2": ([4], 5),
        "?offset=5": ([], 5),
        "?offset=9&limit=3": ([], 5),
        "?after=3": ([3, 4], 2),     # after = seq = index + 1
        "?after=5": ([], 0),
        "?after=0&limit=1": ([0], 5),  # after=0: from iteration 0
        "?after=2&offset=1&limit=1": ([3], 3),
    }
    for query, (indices, count) in cases.items():
        body = client.get(url + query, headers=team.headers).json()
        assert ([it["index"] for it in body["data"]], body["count"]) == (indices, count), query
    for query, count in {"": 1, "?limit=1": 1, "?offset=1": 1, "?status=queued": 1, "?status=done": 0}.items():
        body = client.get("/v1/studies" + query, headers=team.headers).json()
        assert body["count"] == count, query
    assert client.get("/v1/evaluations?offset=3", headers=team.headers).json() == {"data": [], "count": 1}


def test_a_poll_runs_two_small_queries(client, make_team):
    """A study poll: the key, then the study (without its optimizer state); an empty ``?after=``
    poll right after it: the study's id and the new iterations (the key's team is remembered for
    ``DFSM_KEY_CACHE_S``); no COUNT, no BEGIN."""
    team = make_team("acme")
    sid, _ = _seed(client, team.id)
    engine = client.app.state.db.engine
    with _statements(engine) as seen:
        body = client.get(f"/v1/studies/{sid}", headers=team.headers).json()
    assert body["status"] == "queued" and body["spec"]["name"] == "reads" and "optimizer_state" not in body
    assert len(seen) == 2, seen
    assert "optimizer_state" not in seen[1] and re.search(r"\bFROM studies\b", seen[1])
    with _statements(engine) as seen:
        body = client.get(f"/v1/studies/{sid}/iterations?after=5", headers=team.headers).json()
    assert body == {"data": [], "count": 0}
    assert len(seen) == 2 and not any("count(" in q.lower() or "api_keys" in q for q in seen), seen
    # the read sessions are autocommit ones on the app's pool (no BEGIN/ROLLBACK round trips)
    read_bind = client.app.state.read_sessions.kw["bind"]
    assert read_bind.get_execution_options()["isolation_level"] == "AUTOCOMMIT" and read_bind.pool is engine.pool


def test_a_key_revoked_elsewhere_is_refused_once_its_cache_entry_expires(settings, make_team, sessions):
    """The team of a key is remembered ``DFSM_KEY_CACHE_S`` seconds by an API process: a key
    revoked through another process (here: straight in the database) is refused after that
    time; an unknown key is never remembered."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    team = make_team("acme")
    with session_scope(sessions) as s:
        row, key = repo.create_api_key(s, team.id, TEST_PEPPER.encode(), label="elsewhere")
    headers = {"Authorization": f"Bearer {key}"}
    with TestClient(create_app(settings.model_copy(update={"key_cache_s": 0.5}))) as client:
        assert client.get("/v1/teams/me", headers=headers).json()["name"] == "acme"
        with session_scope(sessions) as s:
            repo.revoke_api_key(s, team.id, row.id)
        t_revoked = time.monotonic()
        assert client.get("/v1/teams/me", headers=headers).status_code == 200  # still remembered
        time.sleep(max(0.0, 0.6 - (time.monotonic() - t_revoked)))
        r = client.get("/v1/teams/me", headers=headers)
        assert (r.status_code, problem(r)) == (401, UNAUTHORIZED)
        with _statements(client.app.state.db.engine) as seen:
            for _ in range(2):
                assert client.get("/v1/teams/me", headers=headers).status_code == 401
        assert sum("api_keys" in q for q in seen) == 2, "a refused key is looked up every time"
    with TestClient(create_app(settings.model_copy(update={"key_cache_s": 0.0}))) as client:
        assert client.app.state.key_cache is None
        with _statements(client.app.state.db.engine) as seen:
            for _ in range(2):
                assert client.get("/v1/teams/me", headers=team.headers).status_code == 200
        assert sum("api_keys" in q for q in seen) == 2, "DFSM_KEY_CACHE_S=0 looks every key up"


def test_idle_connections_are_pinged_and_dead_ones_replaced(backend, db_url):
    """``ping_idle_s`` (the API's ``DFSM_DB_PING_IDLE_S``): a pooled connection in steady use is
    not pinged; one idle longer that the server closed meanwhile is replaced at checkout, and
    the request on it succeeds."""
    if backend != "postgresql":
        pytest.skip("SQLite connections are files: nothing to ping")
    from sqlalchemy import text

    from service.store.session import make_engine

    engine = make_engine(db_url, pool_size=1, max_overflow=0, ping_idle_s=0.3)
    admin = make_engine(db_url)
    try:
        assert not engine.pool._pre_ping
        with engine.connect() as c:
            pid = c.scalar(text("SELECT pg_backend_pid()"))
        with engine.connect() as c:  # used just now: no ping, same connection
            assert c.scalar(text("SELECT pg_backend_pid()")) == pid
        with admin.connect() as a:
            assert a.scalar(text("SELECT pg_terminate_backend(:p)"), {"p": pid})
        time.sleep(0.5)
        with engine.connect() as c:  # idle 0.5 s: pinged, found dead, replaced
            assert c.scalar(text("SELECT pg_backend_pid()")) != pid
    finally:
        engine.dispose()
        admin.dispose()


def test_get_study_without_state_loads_it_on_access(sessions, make_team):
    team = make_team("acme")
    with session_scope(sessions) as s:
        st = repo.create_study(s, team.id, "s", "controller", "multi", {"name": "s"})
        st.optimizer_state = {"format": 1, "rows": [1, 2, 3]}
        sid = st.id
    with session_scope(sessions) as s:
        st = repo.get_study(s, sid, team_id=team.id, with_state=False)
        assert "optimizer_state" not in st.__dict__  # not read with the row
        assert st.optimizer_state == {"format": 1, "rows": [1, 2, 3]}  # read on access
        assert repo.get_study(s, sid).optimizer_state["rows"] == [1, 2, 3]
        with pytest.raises(repo.NotFound):
            repo.get_study(s, sid, team_id=team.id + 1, with_state=False)
    with session_scope(sessions) as s:
        _, key = repo.create_api_key(s, team.id, TEST_PEPPER.encode())
    with _statements(sessions.kw["bind"]) as seen, session_scope(sessions) as s:
        assert repo.authenticate_key(s, key, TEST_PEPPER.encode()).id == team.id
    assert len(seen) == 1, seen


def test_reads_see_what_was_just_committed(client, make_team):
    team = make_team("acme")
    sid, _ = _seed(client, team.id, iterations=1)
    assert client.get(f"/v1/studies/{sid}", headers=team.headers).json()["status"] == "queued"
    with session_scope(client.app.state.db.sessions) as s:
        repo.set_study_status(s, sid, "running")
        repo.append_iteration(s, sid, 1, center={"omega_pc": 0.2}, radius=0.1)
    assert client.get(f"/v1/studies/{sid}", headers=team.headers).json()["status"] == "running"
    assert client.get(f"/v1/studies/{sid}/iterations?after=1", headers=team.headers).json()["count"] == 1
    assert client.get(f"/v1/studies/{sid}/iterations?after=0", headers=team.headers).json()["count"] == 2


def test_read_routes_keep_their_openapi_contract(client):
    spec = client.get("/openapi.json").json()
    expected = {
        "/v1/studies": {"offset", "limit", "status"},
        "/v1/studies/{study_id}": {"study_id"},
        "/v1/studies/{study_id}/iterations": {"study_id", "offset", "limit", "after"},
        "/v1/studies/{study_id}/evaluations": {"study_id", "offset", "limit", "after"},
        "/v1/studies/{study_id}/optimum": {"study_id"},
        "/v1/studies/{study_id}/pareto": {"study_id"},
        "/v1/evaluations": {"offset", "limit", "state", "fidelity", "after"},
        "/v1/evaluations/{evaluation_id}": {"evaluation_id"},
        "/v1/evaluations/{evaluation_id}/timeseries": {"evaluation_id", "signals", "every"},
    }
    for path, names in expected.items():
        op = spec["paths"][path]["get"]
        assert op["security"] == [{"HTTPBearer": []}], path
        params = {p["name"]: p for p in op.get("parameters", [])}
        assert set(params) == names, path
        assert "requestBody" not in op, path
        if "limit" in params:
            assert params["limit"]["schema"]["maximum"] == repo.MAX_PAGE and params["limit"]["schema"]["minimum"] == 1
            assert params["offset"]["schema"]["minimum"] == 0
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"


def test_pool_settings(backend, db_url, tmp_path, monkeypatch):
    """PostgreSQL pools of the API hold up to 40 connections (10 + 30), as many as its threads."""
    from service.app import create_app

    def settings() -> Settings:
        return Settings(database_url=db_url, artifact_dir=tmp_path, api_key_pepper=TEST_PEPPER, env="test")

    monkeypatch.delenv("DFSM_DB_POOL_SIZE", raising=False)
    monkeypatch.delenv("DFSM_DB_MAX_OVERFLOW", raising=False)
    assert (settings().db_pool_size, settings().db_max_overflow) == (10, 30)
    monkeypatch.setenv("DFSM_DB_POOL_SIZE", "7")
    monkeypatch.setenv("DFSM_DB_MAX_OVERFLOW", "9")
    s = settings()
    assert (s.db_pool_size, s.db_max_overflow) == (7, 9)
    if backend == "sqlite":
        assert s.engine_options() == {}
        return
    assert s.engine_options() == {"pool_size": 7, "max_overflow": 9, "ping_idle_s": 10.0}
    app = create_app(s)
    try:
        pool = app.state.db.engine.pool
        assert (pool.size(), pool._max_overflow) == (7, 9)
        assert not pool._pre_ping  # only idle connections are pinged (test_idle_connections_are_pinged)
    finally:
        app.state.db.engine.dispose()


def test_more_simultaneous_submits_than_pool_connections_all_succeed(backend, db_url, tmp_path, make_team):
    """64 simultaneous submits (more than the 40 threads) against a pool of 2 connections (PostgreSQL; SQLite's default
    pool holds 15): every one is a 201. Without the app's in-flight limit the threads and
    connections wait on each other until the pool timeout, then answer 500."""
    import asyncio
    import copy

    import httpx

    from service.app import create_app
    from service.orchestration.dispatch import RecordingDispatcher

    from .test_studies_api import TINY

    s = Settings(database_url=db_url, artifact_dir=tmp_path / "a", api_key_pepper=TEST_PEPPER, env="test",
                 redis_url=None, db_pool_size=2, db_max_overflow=0)
    app = create_app(s)
    app.state.dispatcher = RecordingDispatcher()  # jobs recorded, not run
    team = make_team("burst")

    async def burst():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test", timeout=60.0) as c:
            return await asyncio.gather(*[
                c.post("/v1/studies", json={"spec": copy.deepcopy(TINY), "name": f"s{i}"}, headers=team.headers)
                for i in range(64)])

    t0 = time.monotonic()
    replies = asyncio.run(burst())
    assert [r.status_code for r in replies] == [201] * 64, [r.text for r in replies if r.status_code != 201][:2]
    assert time.monotonic() - t0 < 25.0, "no request waited for the pool timeout"
    app.state.db.engine.dispose()
