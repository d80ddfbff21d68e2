"""The bad-input corpus of issue #15 as regression tests (SQLite and PostgreSQL, real HTTP
through TestClient): integers beyond the columns' range, oversized bodies, unknown fields,
inputs that must not be echoed, one error shape, a pepper that is too weak, idempotent
submits, team isolation by id and name, and the per-team limit of running studies.

Every answer checked here is a 4xx (or the documented 2xx), never a 5xx, and every error is
RFC 9457 problem details (``problem(r)`` checks the media type, ``type``, ``title``,
``status``).
"""
from __future__ import annotations

import copy
import json

import pytest
from pydantic import ValidationError

from service.store.settings import Settings
from service.store.session import session_scope

from .conftest import TEST_PEPPER, problem, row_counts
from .test_models_api import recording, upload_csv
from .test_studies_api import TINY

BIG = [2**31, 2**31 + 1, 2**32, 2**63, 2**64, 10**30]


def _no_5xx(r, what):
    assert r.status_code < 500, (what, r.status_code, r.text[:500])


# ------------------------------------------------------------------ integers beyond the columns
def test_integers_beyond_the_columns_are_4xx_never_500(client, make_team):
    team = make_team("acme")
    h = team.headers
    paths = ["/v1/studies/{}", "/v1/studies/{}/iterations", "/v1/studies/{}/evaluations", "/v1/studies/{}/optimum",
             "/v1/studies/{}/pareto", "/v1/studies/{}/hf-requests", "/v1/evaluations/{}",
             "/v1/evaluations/{}/timeseries", "/v1/datasets/{}", "/v1/models/{}", "/v1/models/{}/file",
             "/v1/hf-requests/{}", "/v1/hf-requests/{}/bundle"]
    for n in BIG + [0, -1, -(2**63)]:
        for p in paths:
            r = client.get(p.format(n), headers=h)
            _no_5xx(r, p.format(n))
            assert r.status_code in (404, 422), (p.format(n), r.text)
            body = problem(r)
            if r.status_code == 422:
                assert r.json()["field"] in ("study_id", "evaluation_id", "dataset_id", "model_id", "request_id")
            else:
                assert body["detail"].endswith("not found"), body
        for p in ("/v1/studies/{}/cancel", "/v1/studies/{}/resume"):
            r = client.post(p.format(n), headers=h)
            assert r.status_code in (404, 422), (p, r.text)
            problem(r)
        r = client.delete(f"/v1/teams/me/keys/{n}", headers=h)
        assert r.status_code in (404, 422) and problem(r)
    for q in ("/v1/evaluations?after={}", "/v1/studies?offset={}", "/v1/datasets?offset={}",
              "/v1/hf-requests?study_id={}", "/v1/models?offset={}", "/v1/evaluations?offset={}"):
        for n in BIG:
            r = client.get(q.format(n), headers=h)
            assert r.status_code == 422, (q.format(n), r.text)
            assert problem(r) and r.json()["field"] in ("after", "offset", "study_id")
            assert r.json()["errors"][0]["msg"].startswith("Input should be less than or equal to 2147483647")
    sid = 1
    for n in BIG:
        for q in (f"/v1/studies/{sid}/iterations?after={n}", f"/v1/studies/{sid}/evaluations?after={n}"):
            r = client.get(q, headers=h)
            assert r.status_code == 422 and r.json()["field"] == "after", r.text
    with recording(client):
        for n in BIG:
            r = client.post("/v1/models", headers=h, json={"dataset_ids": [n]})
            assert r.status_code == 422 and r.json()["field"] == "dataset_ids[0]", r.text
            problem(r)
            spec = {**copy.deepcopy(TINY), "fidelity": "low", "dfsm": {"model_id": n}}
            r = client.post("/v1/studies", headers=h, json={"spec": spec})
            assert r.status_code in (404, 422), r.text
            problem(r)
    assert row_counts(client.app.state.db.engine, "studies", "dfsm_models") == {"studies": 0, "dfsm_models": 0}


def test_the_repository_treats_an_id_beyond_the_column_as_missing(sessions):
    from service.store import repository as repo

    with session_scope(sessions) as s:
        for n in BIG + [0, -5, True, 1.5, "7"]:
            for fn, detail in ((lambda: repo.get_study(s, n), "Study not found"),
                               (lambda: repo.get_evaluation(s, n), "Evaluation not found"),
                               (lambda: repo.get_model(s, n), "Model not found"),
                               (lambda: repo.get_hf_request(s, n), "HF request not found"),
                               (lambda: repo.get_dataset(s, 1, n), "Dataset not found")):
                with pytest.raises(repo.NotFound) as info:
                    fn()
                assert info.value.detail == detail


# ------------------------------------------------------------------ bodies: size, shape, echo
def test_a_json_body_beyond_the_limit_is_413_before_parsing(db_url, tmp_path, make_team):
    from fastapi.testclient import TestClient

    from service.app import create_app

    team = make_team("big")
    settings = Settings(database_url=db_url, artifact_dir=tmp_path / "a", api_key_pepper=TEST_PEPPER, env="test",
                        max_body_bytes=10_000)
    with TestClient(create_app(settings)) as c, recording(c) as rec:
        big = json.dumps({"spec": {**TINY, "pad": "x" * 20_000}})
        r = c.post("/v1/studies", headers={**team.headers, "Content-Type": "application/json"}, content=big)
        assert (r.status_code, problem(r)) == (413, {"detail": "the request body is larger than the limit of 10000 "
                                                               "bytes (DFSM_MAX_BODY_BYTES)"})

        def chunks():  # no Content-Length: counted while it streams
            for _ in range(30):
                yield b" " * 1000
            yield b"{}"

        r = c.post("/v1/studies", headers={**team.headers, "Content-Type": "application/json"}, content=chunks())
        assert r.status_code == 413 and problem(r)
        r = c.post("/v1/studies", headers=team.headers, json={"spec": TINY})  # a normal one still goes through
        assert r.status_code == 201, r.text
        assert rec.calls == [("advance", r.json()["id"], False)]


def test_a_422_does_not_echo_a_large_input(client, make_team):
    team = make_team("echo")
    for body in ({"spec": "A" * 500_000}, {"spec": [1] * 100_000}, {"spec": {"name": "n", "variables": "V" * 400_000}},
                 {"spec": TINY, "name": "N" * 300_000}):
        r = client.post("/v1/studies", headers=team.headers, json=body)
        assert r.status_code == 422, r.text[:300]
        problem(r)
        assert len(r.content) < 5_000, f"a 422 of {len(r.content)} bytes echoes the input"
        assert "AAAAAAAAAA" not in r.text and "VVVVVVVVVV" not in r.text and "NNNNNNNNNN" not in r.text


def test_unknown_fields_are_refused_in_every_request_body(client, make_team):
    team = make_team("extra")
    with recording(client) as rec:
        r = client.post("/v1/studies", headers=team.headers, json={"spec": TINY, "nmae": "typo"})
        assert r.status_code == 422 and r.json()["field"] == "nmae" and r.json()["errors"][0]["type"] == \
            "extra_forbidden", r.text
        r = client.post("/v1/teams/me/keys", headers=team.headers, json={"label": "ci", "scope": "all"})
        assert r.status_code == 422 and r.json()["field"] == "scope", r.text
        r = client.post("/v1/models", headers=team.headers, json={"dataset_ids": [1], "fitt": {}})
        assert r.status_code == 422 and r.json()["field"] == "fitt", r.text
    assert rec.calls == []
    assert row_counts(client.app.state.db.engine, "studies") == {"studies": 0}


def test_every_error_is_problem_details(client, make_team):
    team = make_team("shape")
    cases = [
        (client.get("/v1/studies"), 401),
        (client.get("/v1/nope", headers=team.headers), 404),
        (client.delete("/v1/studies", headers=team.headers), 405),
        (client.post("/v1/studies", headers={**team.headers, "Content-Type": "application/json"}, content=b"{not json"),
         422),
        (client.post("/v1/studies", headers=team.headers, json=[1, 2]), 422),
        (client.get("/v1/studies/abc", headers=team.headers), 422),
        (client.get("/v1/studies?limit=0", headers=team.headers), 422),
        (client.post("/v1/datasets", headers=team.headers, json={}), 415),
    ]
    for r, code in cases:
        assert r.status_code == code, (code, r.text)
        problem(r)
    assert "GET" in cases[2][0].headers["allow"] and "POST" in cases[2][0].headers["allow"]
    assert cases[5][0].json()["errors"] == [{"field": "study_id", "msg": "Input should be a valid integer, unable "
                                                                         "to parse string as an integer",
                                             "type": "int_parsing"}]


def test_an_unhandled_error_is_a_problem_500_and_the_app_goes_on(client, make_team):
    def boom():
        raise RuntimeError("secret internals /srv/x")

    client.app.add_api_route("/v1/boom", boom)
    r = client.get("/v1/boom")
    assert (r.status_code, problem(r)) == (500, {"detail": "Internal server error"})
    assert "secret" not in r.text and "RuntimeError" not in r.text
    assert client.get("/v1/health").status_code == 200


def test_the_openapi_document_describes_the_problem_shape(client):
    doc = client.get("/openapi.json").json()
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    assert set(doc["components"]["schemas"]["Problem"]["required"]) >= {"title", "status", "detail"}
    for path, item in doc["paths"].items():
        for method, op in item.items():
            for code, resp in op["responses"].items():
                if code[0] in "45":
                    assert list(resp["content"]) == ["application/problem+json"], (path, method, code)
            assert "500" in op["responses"], (path, method)
            if path != "/v1/health":
                assert "401" in op["responses"], (path, method)
    post = doc["paths"]["/v1/studies"]["post"]
    assert {"413", "422"} <= set(post["responses"])
    assert any(p["name"] == "Idempotency-Key" and p["in"] == "header" for p in post["parameters"])


# ------------------------------------------------------------------ settings
@pytest.mark.parametrize("pepper", ["", "x", " changethis", "changethis ", "CHANGEME", "secret", "a" * 31])
def test_production_refuses_a_weak_pepper(pepper):
    for env in ("production", "staging"):
        with pytest.raises(ValidationError, match="DFSM_API_KEY_PEPPER"):
            Settings(env=env, api_key_pepper=pepper)


def test_production_accepts_a_long_random_pepper_and_development_only_warns(caplog):
    import secrets

    assert Settings(env="production", api_key_pepper=secrets.token_urlsafe(32)).env == "production"
    assert Settings(env="production", api_key_pepper="q" * 32).env == "production"
    Settings(env="development", api_key_pepper="changethis")
    assert "placeholder" in caplog.text
    with pytest.raises(ValidationError):
        Settings(env="test", api_key_pepper="changethis")


# ------------------------------------------------------------------ Idempotency-Key
def test_a_retried_submit_with_its_idempotency_key_returns_the_first_study(client, make_team):
    a, b = make_team("alpha"), make_team("beta")
    key = {"Idempotency-Key": "3f2c9a51-5d6e-4c1b-9a0f-6b1d2e3f4a5b"}
    with recording(client) as rec:
        first = client.post("/v1/studies", headers={**a.headers, **key}, json={"spec": TINY})
        assert first.status_code == 201 and "idempotent-replayed" not in first.headers
        again = client.post("/v1/studies", headers={**a.headers, **key}, json={"spec": TINY})
        assert again.status_code == 201 and again.headers["idempotent-replayed"] == "true"
        assert again.json()["id"] == first.json()["id"] and again.headers["location"] == first.headers["location"]
        other = client.post("/v1/studies", headers={**a.headers, **key}, json={"spec": TINY, "name": "other"})
        assert other.status_code == 422 and other.json()["field"] == "Idempotency-Key", other.text
        problem(other)
        theirs = client.post("/v1/studies", headers={**b.headers, **key}, json={"spec": TINY})
        assert theirs.status_code == 201 and theirs.json()["id"] != first.json()["id"], "keys are per team"
        bad = client.post("/v1/studies", headers={**a.headers, "Idempotency-Key": "has space"}, json={"spec": TINY})
        assert bad.status_code == 422 and bad.json()["field"] == "Idempotency-Key"
        plain = client.post("/v1/studies", headers=a.headers, json={"spec": TINY})  # no key: a new study
        assert plain.status_code == 201
    assert [c[1] for c in rec.calls] == [first.json()["id"], theirs.json()["id"], plain.json()["id"]], \
        "the retry sent nothing"
    assert row_counts(client.app.state.db.engine, "studies") == {"studies": 3}


def test_idempotency_key_on_the_uploads_and_models(client, make_team):
    team = make_team("up")
    key = {"Idempotency-Key": "upload-1"}
    from .test_models_api import _csv

    files = {"files": ("tiny.csv", _csv())}
    r1 = client.post("/v1/datasets", headers={**team.headers, **key}, files=files)
    r2 = client.post("/v1/datasets", headers={**team.headers, **key}, files={"files": ("tiny.csv", _csv())})
    assert r1.status_code == r2.status_code == 201, (r1.text, r2.text)
    assert r2.json()["id"] == r1.json()["id"] and r2.headers["idempotent-replayed"] == "true"
    r3 = client.post("/v1/datasets", headers={**team.headers, **key}, files={"files": ("tiny.csv", _csv(60))})
    assert r3.status_code == 422 and r3.json()["field"] == "Idempotency-Key"
    assert row_counts(client.app.state.db.engine, "datasets") == {"datasets": 1}
    with recording(client) as rec:
        body = {"dataset_ids": [r1.json()["id"]]}
        m1 = client.post("/v1/models", headers={**team.headers, "Idempotency-Key": "fit-1"}, json=body)
        m2 = client.post("/v1/models", headers={**team.headers, "Idempotency-Key": "fit-1"}, json=body)
        assert m1.status_code == m2.status_code == 201 and m1.json()["id"] == m2.json()["id"]
    assert rec.calls == [("fit_model", m1.json()["id"])]


# ------------------------------------------------------------------ team isolation
def test_team_b_can_neither_read_nor_use_anything_of_team_a(client, make_team):
    a, b = make_team("alpha"), make_team("beta")
    with recording(client):
        ds = upload_csv(client, a)["id"]
        mid = client.post("/v1/models", headers=a.headers, json={"dataset_ids": [ds]}).json()["id"]
        sid = client.post("/v1/studies", headers={**a.headers, "Idempotency-Key": "shared-name"},
                          json={"spec": TINY, "name": "alpha-secret-study"}).json()["id"]
        keys = client.get("/v1/teams/me/keys", headers=a.headers).json()["data"]
        reads = [f"/v1/studies/{sid}", f"/v1/studies/{sid}/iterations", f"/v1/studies/{sid}/evaluations",
                 f"/v1/studies/{sid}/optimum", f"/v1/studies/{sid}/pareto", f"/v1/studies/{sid}/hf-requests",
                 f"/v1/datasets/{ds}", f"/v1/models/{mid}", f"/v1/models/{mid}/file"]
        for p in reads:
            r = client.get(p, headers=b.headers)
            assert r.status_code == 404, (p, r.text)
            assert client.get(p, headers=a.headers).status_code in (200, 404, 409)
        for p in (f"/v1/studies/{sid}/cancel", f"/v1/studies/{sid}/resume"):
            assert client.post(p, headers=b.headers).status_code == 404
        assert client.delete(f"/v1/teams/me/keys/{keys[0]['id']}", headers=b.headers).status_code == 404
        # use: A's dataset in B's model, A's model in B's study
        r = client.post("/v1/models", headers=b.headers, json={"dataset_ids": [ds]})
        assert (r.status_code, problem(r)) == (404, {"detail": f"Dataset not found (dataset_ids[0]: {ds})"})
        spec = {**copy.deepcopy(TINY), "fidelity": "low", "dfsm": {"model_id": mid}}
        r = client.post("/v1/studies", headers=b.headers, json={"spec": spec})
        assert r.status_code in (404, 422) and str(mid) in r.json()["detail"], r.text
        # by name: A's idempotency key gives B its own study, never A's; B's lists hold nothing of A's
        r = client.post("/v1/studies", headers={**b.headers, "Idempotency-Key": "shared-name"},
                        json={"spec": TINY, "name": "alpha-secret-study"})
        assert r.status_code == 201 and r.json()["id"] != sid and "idempotent-replayed" not in r.headers
        for p in ("/v1/studies", "/v1/datasets", "/v1/models", "/v1/evaluations", "/v1/hf-requests",
                  "/v1/teams/me/keys"):
            listing = client.get(p, headers=b.headers).json()
            assert all(item.get("id") not in (sid, ds, mid) or p in ("/v1/studies", "/v1/teams/me/keys", "/v1/evaluations")
                       for item in listing["data"]), p
        studies_b = client.get("/v1/studies", headers=b.headers).json()["data"]
        assert [s["id"] for s in studies_b] == [r.json()["id"]]
        assert client.get("/v1/datasets", headers=b.headers).json()["count"] == 0
        assert client.get("/v1/models", headers=b.headers).json()["count"] == 0


# ------------------------------------------------------------------ per-team limit of running studies
def test_a_team_runs_at_most_its_limit_of_studies_at_once(sessions, make_team, tmp_path):
    from service.store.artifacts import ArtifactStore
    from service.store import repository as repo
    from service.store.models import Study
    from service.store.worker_settings import WorkerSettings
    from service.orchestration.dispatch import RecordingDispatcher
    from service.orchestration.context import Context
    from service.orchestration.runner import advance

    a, b = make_team("busy"), make_team("other")
    out = RecordingDispatcher()
    ctx = Context(sessions=sessions, dispatcher=out, config=WorkerSettings(team_max_running=2),
                  artifacts=ArtifactStore(tmp_path / "art").ensure())
    spec = {**copy.deepcopy(TINY), "fidelity": "high", "optimizer": {"single": {"max_evals": 3}}}
    with session_scope(sessions) as s:
        ids = [repo.create_study(s, a.id, f"s{i}", "controller", "high", spec).id for i in range(3)]
        other = repo.create_study(s, b.id, "b", "controller", "high", spec).id
    outcomes = [advance(ctx, i) for i in ids]
    assert outcomes[0].startswith("awaiting") and outcomes[1].startswith("awaiting"), outcomes
    assert outcomes[2] == "held: the team's limit of running studies is reached"
    assert advance(ctx, other).startswith("awaiting"), "another team is not held by this team's studies"
    with session_scope(sessions) as s:
        assert s.get(Study, ids[2]).status == "queued" and s.get(Study, ids[2]).started_at is None
        repo.request_cancel(s, a.id, ids[0])
    assert advance(ctx, ids[2]).startswith("awaiting"), "a place is free once one is cancelled"


# ------------------------------------------------------------------ staging folders of killed HF tasks
def test_the_sweeper_removes_the_work_folders_of_killed_hf_tasks(sessions, tmp_path):
    import os
    import socket
    import subprocess
    import sys

    from service.store.artifacts import ArtifactStore
    from service.store.worker_settings import WorkerSettings
    from service.orchestration.dispatch import RecordingDispatcher
    from service.orchestration.context import Context
    from service.orchestration.sweeper import sweep_staging

    store = ArtifactStore(tmp_path / "art").ensure()
    root = store.root / store.STAGING
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()  # a pid that has exited
    host = socket.gethostname()
    killed = root / f"hifi-{host}-{dead}-17-abc123"
    alive = root / f"hifi-{host}-{os.getpid()}-18-def456"
    upload = root / "up-xyz"
    for d in (killed, alive, upload):
        d.mkdir(parents=True)
    (killed / "case.fst").write_text("left by a killed task")
    ctx = Context(sessions=sessions, dispatcher=RecordingDispatcher(), config=WorkerSettings(), artifacts=store)
    assert sweep_staging(ctx) == [killed.name]
    assert not killed.exists() and alive.is_dir() and upload.is_dir(), "live work and uploads are left alone"


def test_options_answers_the_allowed_methods(client):
    r = client.options("/v1/studies")
    assert r.status_code == 204 and set(r.headers["allow"].split(", ")) == {"GET", "HEAD", "POST", "OPTIONS"}
    r = client.options("/v1/studies/12")  # DELETE: a finished study (the product branch's route)
    assert r.status_code == 204 and set(r.headers["allow"].split(", ")) == {"GET", "HEAD", "DELETE", "OPTIONS"}
    r = client.put("/v1/studies/12")
    assert r.status_code == 405 and r.headers["allow"] == "DELETE, GET, HEAD" and problem(r)
