"""A study on a stored DFSM (``spec.dfsm = {model_id: N}``): the model fitted by ``POST
/v1/models`` on uploaded OpenFAST runs is the study's low fidelity; refusals name the field
and store nothing. SQLite and PostgreSQL, in-process executor."""
from __future__ import annotations

import copy
import time

import pytest

from .conftest import row_counts
from .test_models_api import TRAINING, poll, recording, upload

LF_ON_MODEL = {
    "name": "lf_on_stored_model",
    "kind": "controller",
    "fidelity": "low",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18},
                  {"name": "zeta_pc", "lower": 0.6, "upper": 3.0, "x0": 2.2}],
    "objectives": ["del_t"],
    "constraints": [{"name": "overspeed_ratio", "upper": 1.25}],
    "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 160, "transient": 40},
    "optimizer": {"single": {"max_evals": 6}},
}


def _spec(model_id):
    spec = copy.deepcopy(LF_ON_MODEL)
    spec["dfsm"] = {"model_id": model_id}
    return spec


def _poll_study(client, headers, sid, timeout=240.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        body = client.get(f"/v1/studies/{sid}", headers=headers).json()
        if body["status"] in ("done", "failed", "cancelled"):
            return body
        assert time.monotonic() < deadline, f"study {sid} stuck in {body['status']}"
        time.sleep(0.2)


@pytest.fixture
def fitted(client, make_team, openfast_dir):
    team = make_team("acme")
    ds = upload(client, team, [openfast_dir / n for n in TRAINING])
    r = client.post("/v1/models", headers=team.headers, json={"dataset_ids": [ds["id"]]})
    assert r.status_code == 201, r.text
    body = poll(client, team, r.json()["id"])
    assert body["status"] == "done", body["error"]
    return team, body["id"]


def test_low_fidelity_study_on_a_stored_model(client, fitted):
    team, mid = fitted
    r = client.post("/v1/studies", json={"spec": _spec(mid)}, headers=team.headers)
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["model_id"] == mid
    assert created["spec"]["dfsm"] == {"model_id": mid}, "the spec shown carries the id, not the server path"
    body = _poll_study(client, team.headers, created["id"])
    assert body["status"] == "done", body.get("error")
    assert body["model_id"] == mid
    opt = client.get(f"/v1/studies/{created['id']}/optimum", headers=team.headers)
    assert opt.status_code == 200, opt.text
    assert opt.json()["metrics"]["del_t"] > 0 and opt.json()["n_hf"] == 0 and opt.json()["n_lf"] >= 1
    evs = client.get(f"/v1/studies/{created['id']}/evaluations", headers=team.headers).json()
    assert not [e for e in evs["data"] if e["fidelity"] == "high"], "a stored model means no HF training runs"


def test_stored_model_refusals_name_the_field_and_store_nothing(client, fitted, make_team):
    team, mid = fitted
    other = make_team("rival")
    before = row_counts(client.app.state.db.engine, "studies", "evaluations")
    cases = [
        (other.headers, _spec(mid), 404, f"Model not found (dfsm.model_id: {mid})"),
        (team.headers, _spec(mid + 999), 404, f"Model not found (dfsm.model_id: {mid + 999})"),
        (team.headers, _spec("7"), 422, "dfsm.model_id: must be an integer"),
        (team.headers, _spec(2**31), 422, "dfsm.model_id: must be an id from 1 to 2147483647"),
        (team.headers, _spec(2**63), 422, "dfsm.model_id: must be an id from 1 to 2147483647"),
        (team.headers, _spec(0), 422, "dfsm.model_id: must be an id from 1 to 2147483647"),
        (team.headers, {**_spec(mid), "dfsm": {"model_id": mid, "build": {}}}, 422,
         "dfsm.model_id: give model_id alone, not with build"),
    ]
    # team A's model by its server path (absolute, or the name inside the artifact folder): refused as
    # any path outside the allowed folders is (none by default), with the same answer as a missing file
    from service.store import repository as repo
    from service.store.session import session_scope

    with session_scope(client.app.state.db.sessions) as s:
        rel = repo.get_model(s, mid).artifact_path
    absolute = str(client.app.state.artifacts.path(rel))
    refused = "is not a file this study may use: name a file the team owns by id"
    for path in (absolute, rel, absolute + ".missing", "/etc/shadow"):
        cases.append((other.headers, {**_spec(mid), "dfsm": {"model": path}}, 422, f"dfsm.model: {path!r} {refused}"))
    cases.append((other.headers, {**_spec(mid), "dfsm": {"model_id": mid, "model": absolute}}, 422,
                  f"dfsm.model: {absolute!r} {refused}"))
    for headers, spec, code, detail in cases:
        r = client.post("/v1/studies", json={"spec": spec}, headers=headers)
        assert r.status_code == code, (spec["dfsm"], r.text)
        assert r.json()["detail"].startswith(detail), r.json()
        assert client.app.state.artifacts.root.as_posix() not in r.json()["detail"].replace(absolute, ""), r.json()
    assert row_counts(client.app.state.db.engine, "studies", "evaluations") == before, "nothing stored"


def test_a_model_that_is_not_done_is_refused(client, make_team, openfast_dir):
    team = make_team("acme")
    ds = upload(client, team, [openfast_dir / TRAINING[0]])
    with recording(client):  # the fit job is recorded, not run: the model stays queued
        mid = client.post("/v1/models", headers=team.headers, json={"dataset_ids": [ds["id"]]}).json()["id"]
    before = row_counts(client.app.state.db.engine, "studies", "evaluations")
    r = client.post("/v1/studies", json={"spec": _spec(mid)}, headers=team.headers)
    assert r.status_code == 422
    assert r.json()["detail"].startswith(f"dfsm.model_id: model {mid} is queued"), r.json()
    assert row_counts(client.app.state.db.engine, "studies", "evaluations") == before
