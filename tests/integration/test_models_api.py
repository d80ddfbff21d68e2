"""DFSM models over HTTP (``/v1/models``): fit on uploaded datasets as a job, poll, report, file.

On SQLite and PostgreSQL (the ``client`` fixture), with the in-process executor the app
starts when ``REDIS_URL`` is unset (the embedded default). The real OpenFAST runs of the
shared data are the uploads. Every refusal asserts the status, the detail and that nothing
was stored (no model row, no model file, no job sent).
"""
from __future__ import annotations

import time
from datetime import timedelta

import pytest
from sqlalchemy import update

from dfsm_core.dfsm import DFSM
from service.store import repository as repo
from service.store.models import DFSMModel
from service.store.session import session_scope
from service.store.worker_settings import WorkerSettings
from service.orchestration.dispatch import RecordingDispatcher
from service.orchestration.model_fits import run_model_fit, sweep_models
from service.orchestration.context import Context

from .conftest import row_counts, problem

TERMINAL = ("done", "failed")
TRAINING = ("U12_S12001.outb", "U14_S14001.outb", "U16_S16001.outb")


def _csv(rows: int = 50) -> bytes:
    lines = ["Time,Wind1VelX,GenSpeed,BldPitch1"]
    lines += [f"{i * 0.1:.4f},{11.0 + 0.1 * (i % 7):.4f},{7.5 + 0.01 * i:.4f},{2.0 + 0.001 * i:.5f}" for i in range(rows)]
    return ("\n".join(lines) + "\n").encode()


def upload(client, team, paths, name=None) -> dict:
    files = [("files", (p.name, p.read_bytes(), "application/octet-stream")) for p in paths]
    r = client.post("/v1/datasets", headers=team.headers, files=files, data={"name": name} if name else None)
    assert r.status_code == 201, r.text
    return r.json()


def upload_csv(client, team) -> dict:
    r = client.post("/v1/datasets", headers=team.headers, files={"files": ("tiny.csv", _csv())})
    assert r.status_code == 201, r.text
    return r.json()


def poll(client, team, model_id, timeout=240.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(f"/v1/models/{model_id}", headers=team.headers)
        assert r.status_code == 200, r.text
        body = r.json()
        if body["status"] in TERMINAL:
            return body
        assert time.monotonic() < deadline, f"model {model_id} stuck in {body['status']}"
        time.sleep(0.2)


def model_files(settings) -> list:
    root = settings.artifact_dir / "models"
    return sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else []


class recording:
    """Swap the app's dispatcher for a recorder (jobs are recorded, not run)."""

    def __init__(self, client):
        self.client, self.rec = client, RecordingDispatcher()

    def __enter__(self) -> RecordingDispatcher:
        self.saved = self.client.app.state.dispatcher
        self.client.app.state.dispatcher = self.rec
        return self.rec

    def __exit__(self, *exc) -> None:
        self.client.app.state.dispatcher = self.saved


# ------------------------------------------------------------------ the main path
def test_fit_real_openfast_runs_poll_report_and_download(client, settings, make_team, openfast_dir, tmp_path):
    team = make_team("acme")
    ds1 = upload(client, team, [openfast_dir / TRAINING[0], openfast_dir / TRAINING[1]], "seed 1, 12-14 m/s")
    ds2 = upload(client, team, [openfast_dir / TRAINING[2]], "seed 1, 16 m/s")
    mean_wind = {f["filename"]: f["mean_wind"] for d in (ds1, ds2) for f in d["files"]}

    r = client.post("/v1/models", headers=team.headers,
                    json={"name": "seed-1 DFSM", "dataset_ids": [ds1["id"], ds2["id"]], "fit": {"margin": 0.001}})
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["status"] == "queued" and created["name"] == "seed-1 DFSM"
    assert r.headers["location"] == f"/v1/models/{created['id']}"
    assert created["dataset_ids"] == [ds1["id"], ds2["id"]]
    assert created["spec"]["fit"] == {"margin": 0.001}
    assert [f["filename"] for f in created["spec"]["files"]] == list(TRAINING)
    assert all("artifact_path" not in f for f in created["spec"]["files"]), "server paths are not shown"
    assert created["summary"] is None and created["fit_report"] is None

    body = poll(client, team, created["id"])
    assert body["status"] == "done", body["error"]
    assert body["error"] is None and body["attempts"] == 0 and body["finished_at"]
    summ, rep = body["summary"], body["fit_report"]
    assert summ["max_real_eig_grid"] < 0 and summ["max_real_eig_grid"] <= -0.001 + 1e-12, "stable with the margin"
    assert summ["n_bins"] == 3 and summ["n_runs"] == 3 and summ["construction_s"] > 0
    assert rep["max_real_eig_grid"] == summ["max_real_eig_grid"] and rep["construction_s"] == summ["construction_s"]
    assert len(rep["bins"]) == 3
    for b, name in zip(rep["bins"], TRAINING):  # one bin per run, in wind order, at the run's mean wind
        assert b["runs"] == [name], "the report names the client's files, not server paths"
        assert b["wind"] == pytest.approx(mean_wind[name], abs=0.5)
        assert round(b["wind"]) == int(name[1:3])
        assert b["modes"]["max_real"] < 0
    assert summ["winds"] == [b["wind"] for b in rep["bins"]]
    assert [t["source"] for t in rep["training"]] == list(TRAINING)
    assert rep["fit_spec"]["margin"] == 0.001 and rep["fit_spec"]["inputs"][0] == "wind_rotor_free"

    r = client.get(f"/v1/models/{created['id']}/file", headers=team.headers)
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    assert f'filename="model_{created["id"]}.dfsm.npz"' in r.headers["content-disposition"]
    path = tmp_path / "downloaded.dfsm.npz"
    path.write_bytes(r.content)
    model = DFSM.load(path)
    assert model.fingerprint() == body["fingerprint"] == r.headers["x-dfsm-fingerprint"]
    assert list(model.winds) == pytest.approx(summ["winds"])
    assert model.max_real_eig()[0] == pytest.approx(summ["max_real_eig_grid"])
    assert len(model_files(settings)) == 1

    listed = client.get("/v1/models", headers=team.headers).json()
    assert listed["count"] == 1 and listed["data"][0]["id"] == created["id"]
    assert listed["data"][0]["summary"] == summ and "fit_report" not in listed["data"][0]

    # a re-delivered job for a done model does nothing
    ex = client.app.state.dispatcher
    assert run_model_fit(ex.ctx, created["id"]) == "skipped"
    again = client.get(f"/v1/models/{created['id']}", headers=team.headers).json()
    assert again == body and len(model_files(settings)) == 1


def test_runs_too_short_to_fit_fail_the_model_with_a_reason_naming_the_file(client, settings, make_team,
                                                                               openfast_dir):
    team = make_team("acme")
    ds = upload(client, team, [openfast_dir / "smoke_U12_steady.out"])
    r = client.post("/v1/models", headers=team.headers, json={"dataset_ids": [ds["id"]]})
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "dfsm of smoke_U12_steady"
    body = poll(client, team, r.json()["id"])
    assert body["status"] == "failed"
    assert body["error"].startswith("smoke_U12_steady.out: too short to fit: 60.0 s record"), body["error"]
    assert "Traceback" not in body["error"] and str(settings.artifact_dir) not in body["error"]
    assert body["summary"] is None and body["fit_report"] is None and body["fingerprint"] is None
    r = client.get(f"/v1/models/{body['id']}/file", headers=team.headers)
    assert r.status_code == 409
    assert r.json()["detail"] == f"model {body['id']} failed, so it has no file: {body['error']}"
    assert model_files(settings) == []


def test_file_is_409_until_the_model_is_done(client, make_team):
    team = make_team("acme")
    ds = upload_csv(client, team)
    with recording(client) as rec:
        r = client.post("/v1/models", headers=team.headers, json={"name": "m", "dataset_ids": [ds["id"]]})
    assert r.status_code == 201
    mid = r.json()["id"]
    assert rec.calls == [("fit_model", mid)], "the job is sent once, after the commit"
    r = client.get(f"/v1/models/{mid}/file", headers=team.headers)
    assert (r.status_code, problem(r)) == (409, {"detail": f"model {mid} is queued: its file can be downloaded once "
                                                          f"the fit is done (poll GET /v1/models/{mid})"})


# ------------------------------------------------------------------ bad input: 4xx, nothing stored
def test_bad_requests_name_the_problem_and_store_nothing(client, settings, make_team):
    team, other = make_team("acme"), make_team("other")
    ds = upload_csv(client, team)["id"]
    foreign = upload_csv(client, other)["id"]
    cases = [
        ({"dataset_ids": [ds], "fit": {"margn": 0.01}}, 422,
         lambda d: d.startswith("fit.margn: unknown field; FitSpec fields are states, inputs, outputs")),
        ({"dataset_ids": [ds], "fit": {"margin": "tight"}}, 422,
         lambda d: d.startswith("fit.margin: Input should be a valid number")),
        ({"dataset_ids": [ds], "fit": {"dt": -0.05}}, 422, lambda d: d == "fit.dt: must be a positive number; got -0.05"),
        ({"dataset_ids": [ds], "fit": {"inputs": ["wnd", "gen_torque"]}}, 422,
         lambda d: d.startswith("fit.inputs: unknown signal 'wnd'")),
        ({"dataset_ids": [ds], "fit": {"emphasis": [0.3]}}, 422,
         lambda d: d.startswith("fit.emphasis: must be [f_hz, gain]")),
        ({"dataset_ids": [foreign]}, 404, lambda d: d == f"Dataset not found (dataset_ids[0]: {foreign})"),
        ({"dataset_ids": [ds, ds + 1000]}, 404, lambda d: d == f"Dataset not found (dataset_ids[1]: {ds + 1000})"),
        ({"dataset_ids": [ds, ds]}, 422, lambda d: d == f"dataset_ids[1]: dataset {ds} is already listed at "
                                                        "dataset_ids[0]"),
        ({"dataset_ids": []}, 422, lambda d: d[0]["field"] == "dataset_ids"
         and "at least 1 item" in d[0]["msg"]),
        ({"name": "no datasets"}, 422, lambda d: d[0]["field"] == "dataset_ids" and d[0]["type"] == "missing"),
        ({"dataset_ids": [ds], "fit": {}, "dataset_id": ds}, 422,
         lambda d: d[0]["field"] == "dataset_id" and d[0]["type"] == "extra_forbidden"),
        ({"dataset_ids": [ds], "fit": "margin=0.01"}, 422, lambda d: d[0]["field"] == "fit"),
        ({"dataset_ids": [ds], "name": "x" * 201}, 422, lambda d: d[0]["field"] == "name"),
    ]
    with recording(client) as rec:
        for body, code, check in cases:
            r = client.post("/v1/models", headers=team.headers, json=body)
            assert r.status_code == code, (body, r.text)
            assert check(r.json().get("errors") or problem(r)["detail"]), (body, r.json())
    assert rec.calls == [], "no job was sent"
    assert row_counts(client.app.state.db.engine, "dfsm_models") == {"dfsm_models": 0}
    assert model_files(settings) == []
    assert client.post("/v1/models", json={"dataset_ids": [ds]}).status_code == 401


# ------------------------------------------------------------------ team isolation
def test_another_teams_model_is_not_found_on_every_endpoint(client, make_team):
    a, b = make_team("alpha"), make_team("beta")
    ds = upload_csv(client, a)
    with recording(client):
        mid = client.post("/v1/models", headers=a.headers, json={"dataset_ids": [ds["id"]]}).json()["id"]
    for team, i in ((b, mid), (a, mid + 1000)):
        for path in (f"/v1/models/{i}", f"/v1/models/{i}/file"):
            r = client.get(path, headers=team.headers)
            assert (r.status_code, problem(r)) == (404, {"detail": "Model not found"}), (team.name, path)
    assert client.get("/v1/models", headers=b.headers).json() == {"data": [], "count": 0}
    r = client.post("/v1/models", headers=b.headers, json={"dataset_ids": [ds["id"]]})
    assert (r.status_code, problem(r)) == (404, {"detail": f"Dataset not found (dataset_ids[0]: {ds['id']})"})
    assert client.get(f"/v1/models/{mid}", headers=a.headers).status_code == 200
    assert client.get("/v1/models", headers=a.headers).json()["count"] == 1


def test_list_paginates_newest_first(client, make_team):
    team = make_team("acme")
    ds = upload_csv(client, team)["id"]
    with recording(client):
        ids = [client.post("/v1/models", headers=team.headers, json={"dataset_ids": [ds]}).json()["id"]
               for _ in range(3)]
    page = client.get("/v1/models?offset=1&limit=1", headers=team.headers).json()
    assert page["count"] == 3 and [m["id"] for m in page["data"]] == [ids[1]]
    assert [m["id"] for m in client.get("/v1/models", headers=team.headers).json()["data"]] == ids[::-1]
    r = client.get("/v1/models?limit=0", headers=team.headers)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "limit"
    r = client.get("/v1/models/abc", headers=team.headers)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "model_id"


# ------------------------------------------------------------------ a lost worker
def test_a_fit_whose_worker_died_is_swept_back_and_refitted(client, make_team, sessions):
    team = make_team("acme")
    ds = upload_csv(client, team)
    with recording(client):
        mid = client.post("/v1/models", headers=team.headers, json={"dataset_ids": [ds["id"]]}).json()["id"]
    with session_scope(sessions) as s:  # a worker claimed it, then died: its heartbeat stops
        assert repo.claim_model(s, mid, "fit@dead:1") is not None
        s.execute(update(DFSMModel).where(DFSMModel.id == mid)
                  .values(heartbeat_at=repo.db_now(s) - timedelta(seconds=60)))
    rec = RecordingDispatcher()
    ctx = Context(sessions=sessions, dispatcher=rec, artifacts=client.app.state.artifacts,
                  config=WorkerSettings(stale_after_s=30, heartbeat_s=1, max_attempts=1, sweep_interval_s=0))
    assert run_model_fit(ctx, mid) == "skipped", "a re-delivered message does not take a running fit"
    report = sweep_models(ctx)
    assert report["models_requeued"] == [mid] and rec.calls == [("fit_model", mid)]
    assert run_model_fit(ctx, mid) == "failed"  # this CSV has no states to fit: a reason, not a traceback
    body = client.get(f"/v1/models/{mid}", headers=team.headers).json()
    assert body["status"] == "failed" and body["attempts"] == 1
    assert body["error"].startswith("tiny.csv: "), body["error"]

    # past the attempt cap the sweeper fails it with a reason
    with recording(client):
        m2 = client.post("/v1/models", headers=team.headers, json={"dataset_ids": [ds["id"]]}).json()["id"]
    for _ in range(2):
        with session_scope(sessions) as s:
            assert repo.claim_model(s, m2, "fit@dead:2") is not None
            s.execute(update(DFSMModel).where(DFSMModel.id == m2)
                      .values(heartbeat_at=repo.db_now(s) - timedelta(seconds=60)))
        sweep_models(ctx)
    body = client.get(f"/v1/models/{m2}", headers=team.headers).json()
    assert body["status"] == "failed" and body["error"].startswith("worker lost: no heartbeat for more than 30 s")


def test_a_fit_left_queued_is_run_when_the_embedded_server_starts_again(client, settings, make_team):
    from fastapi.testclient import TestClient

    from service.app import create_app

    team = make_team("acme")
    ds = upload_csv(client, team)
    with recording(client):  # the process "stops" before its executor ran the job
        mid = client.post("/v1/models", headers=team.headers, json={"dataset_ids": [ds["id"]]}).json()["id"]
    assert client.get(f"/v1/models/{mid}", headers=team.headers).json()["status"] == "queued"
    with TestClient(create_app(settings)) as restarted:
        body = poll(restarted, team, mid, timeout=60)
    assert body["status"] == "failed" and body["error"].startswith("tiny.csv: missing channel"), body
