"""HF requests end to end (TestClient, in-process executor, SQLite AND PostgreSQL), and a study
on the ``openfast`` backend with the stand-in executable.

The ``external`` study's load cases are the recorded runs' cases (12 and 14 m/s, wind seeds
12001 and 14001, wave seeds 512001 and 514001, 400 s, 100 s transient; see
``../shared/data/openfast/README.md``), so each case of a request names the run it is
(``run_name`` ``U12_S12001``...) and the real OpenFAST files can answer it. They were made
with the reference DISCON.IN, not with the requested design point's tuned controller: here
they are stand-ins for the runs an HPC user would make with the bundle.
"""
from __future__ import annotations

import copy
import io
import json
import os
import shutil
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from service.store.models import Evaluation, HFRequest

from tests.fixtures.stand_in_runs import stand_in_run

from .conftest import TEST_PEPPER, problem, row_counts, stored_files
from .test_worker import api, redis_prefix, stack, workers  # noqa: F401 - fixtures of the Celery test

EXTERNAL = {
    "name": "external_hf",
    "kind": "controller",
    "fidelity": "high",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18},
                  {"name": "zeta_pc", "lower": 0.6, "upper": 3.0, "x0": 2.2}],
    "objectives": ["del_t"],
    "constraints": [{"name": "overspeed_ratio", "upper": 1.25}],
    "load_cases": {"mean_winds": [12, 14], "seeds": 1, "duration": 400, "transient": 100},
    "hf": {"backend": "external", "version": "openfast-5.0.0"},
    "optimizer": {"single": {"max_evals": 2}},
}
TERMINAL = ("done", "failed", "cancelled")
NOT_FOUND = {"detail": "HF request not found"}
FAKE = Path(__file__).resolve().parents[1] / "fixtures" / "fake_openfast.py"


def wait_for(client, h, sid, until, timeout=120.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        body = client.get(f"/v1/studies/{sid}", headers=h).json()
        if until(body):
            return body
        assert body["status"] not in TERMINAL or until(body), f"study {sid} ended: {body['status']} {body['error']}"
        assert time.monotonic() < deadline, f"study {sid} stuck: {body['status']} {body['progress']}"
        time.sleep(0.1)


def pending_request(client, h, sid, not_in=()) -> dict:
    """The study's next pending HF request (waits for the study to publish it)."""
    def ready(b):
        ids = b["progress"].get("hf_requests") or []
        return b["status"] == "awaiting_hf" and any(i not in not_in for i in ids)

    body = wait_for(client, h, sid, ready)
    rid = next(i for i in body["progress"]["hf_requests"] if i not in not_in)
    r = client.get(f"/v1/hf-requests/{rid}", headers=h)
    assert r.status_code == 200, r.text
    return r.json()


def answer_files(req: dict, openfast_dir: Path | None = None) -> list:
    """A stand-in run of every case on its own inputs (reference plant, ``tests/fixtures/
    stand_in_runs.py``), sent under the ``.out`` name the case expects."""
    return [("files", (c["expected_files"][1], stand_in_run(c, req["design"]["controller"]).read_bytes()))
            for c in req["cases"]]


def snapshot(client, settings, rid: int) -> tuple:
    """What an upload may change: rows, row states and artifacts, the request, the files."""
    engine = client.app.state.db.engine
    with client.app.state.db.sessions() as s:
        evs = [(e.id, e.state, e.metrics, e.artifacts) for e in s.scalars(select(Evaluation).order_by(Evaluation.id))]
        req = s.get(HFRequest, rid)
        reqs = (req.status, req.uploads, req.uploaded_at)
    return (row_counts(engine, "evaluations", "hf_requests"), evs, reqs, stored_files(settings.artifact_dir))


def answered_state(client, settings, req: dict) -> tuple:
    """The rows of a request, its upload record and the stored outputs and series."""
    ids = [c["evaluation_id"] for c in req["cases"]]
    with client.app.state.db.sessions() as s:
        evs = [(e.id, e.state, e.metrics, e.artifacts, e.finished_at) for e in
               s.scalars(select(Evaluation).where(Evaluation.id.in_(ids)).order_by(Evaluation.id))]
        r = s.get(HFRequest, req["id"])
        rec = (r.uploads, r.uploaded_at)
    files = [p for p in stored_files(settings.artifact_dir) if p.parts[-3] in ("hf_outputs", "timeseries")]
    return evs, rec, files


@pytest.fixture
def external_study(client, make_team):
    team = make_team("acme")
    r = client.post("/v1/studies", json={"spec": EXTERNAL}, headers=team.headers)
    assert r.status_code == 201, r.text
    return team, r.json()["id"]


# ------------------------------------------------------------------ the whole workflow
def test_external_study_waits_for_uploads_resumes_and_finishes(client, settings, external_study, openfast_dir):
    team, sid = external_study
    h = team.headers
    req = pending_request(client, h, sid)
    body = client.get(f"/v1/studies/{sid}", headers=h).json()
    assert body["status"] == "awaiting_hf" and body["progress"]["hf_requests"] == [req["id"]]
    assert req["status"] == "pending" and req["study_id"] == sid and req["study_status"] == "awaiting_hf"
    assert req["design"]["controller"] == {"omega_pc": 0.18, "zeta_pc": 2.2, "Fl_Kp": -4.9, "ptfm_freq": 0.2}
    assert req["backend"] == {"name": "external", "version": "openfast-5.0.0"}
    assert [c["run_name"] for c in req["cases"]] == ["U12_W12001", "U14_W14001"]  # not the reference runs' names
    assert [(c["seed"], c["wave_seed"], c["duration"], c["transient"]) for c in req["cases"]] == [
        (12001, 512001, 400.0, 100.0), (14001, 514001, 400.0, 100.0)]
    assert all(c["state"] == "pending" and c["expected_files"] == [f"{c['case_id']}.outb", f"{c['case_id']}.out"]
               for c in req["cases"])
    assert {"Wind1VelX", "GenSpeed", "TwrBsMyt", "PtfmPitch", "GenPwr"} <= set(req["channels"])
    assert "cannot check which controller" in req["meaning"]
    # the team's pending list, and the study's
    listed = client.get("/v1/hf-requests?status=pending", headers=h).json()
    assert listed["count"] == 1 and listed["data"][0]["id"] == req["id"]
    assert client.get(f"/v1/studies/{sid}/hf-requests", headers=h).json()["count"] == 1
    assert client.get("/v1/hf-requests?status=done", headers=h).json() == {"data": [], "count": 0}
    r = client.get("/v1/hf-requests?status=late", headers=h)
    assert (r.status_code, problem(r)) == (422, {"detail": "HF request status must be one of pending, uploaded, done; "
                                                         "got 'late'"})
    # no HF work runs for it: the rows wait
    time.sleep(0.5)
    assert client.get(f"/v1/studies/{sid}", headers=h).json()["status"] == "awaiting_hf"
    assert {e["state"] for e in client.get(f"/v1/studies/{sid}/evaluations", headers=h).json()["data"]} == {"pending"}

    # the bundle: streamed zip with the manifest, the tuned controller and the inputs per case
    z = client.get(req["bundle_url"], headers=h)
    assert z.status_code == 200 and z.headers["content-type"] == "application/zip"
    assert f'filename="hf_request_{req["id"]}.zip"' in z.headers["content-disposition"]
    with zipfile.ZipFile(io.BytesIO(z.content)) as zf:
        names = set(zf.namelist())
        manifest = json.loads(zf.read("manifest.json"))
        readme = zf.read("README.txt").decode()
    assert {"manifest.json", "README.txt", "DISCON.IN", "Cp_Ct_Cq.IEA15MW.txt"} <= names
    assert manifest["request_id"] == str(req["id"])
    assert [c["case_id"] for c in manifest["cases"]] == [c["case_id"] for c in req["cases"]]
    assert [c["content_key"] for c in manifest["cases"]] == [c["content_key"] for c in req["cases"]]
    for c in manifest["cases"]:
        assert set(c["inputs"].values()) <= names and c["run_name"] in readme
        assert c["expected_files"][0] in readme

    # answer it (the recorded runs of the cases, named as the request expects)
    r = client.post(req["results_url"], headers=h, files=answer_files(req, openfast_dir))
    assert r.status_code == 200, r.text
    answered = r.json()
    assert answered["status"] == "uploaded" and answered["uploaded_at"] is not None
    assert [u["file"] for u in answered["uploads"]] == [c["expected_files"][1] for c in req["cases"]]
    assert [u["evaluation_id"] for u in answered["uploads"]] == [c["evaluation_id"] for c in req["cases"]]
    assert all(c["state"] == "done" for c in answered["cases"])
    for u, c in zip(answered["uploads"], req["cases"]):
        stored = settings.artifact_dir / u["artifact"]
        assert stored.read_bytes() == stand_in_run(c, req["design"]["controller"]).read_bytes(), "kept as uploaded"

    # an answered request: 409 with a message, nothing written twice (the study runs on meanwhile:
    # compare what belongs to this request)
    before = answered_state(client, settings, req)
    again = client.post(req["results_url"], headers=h, files=answer_files(req, openfast_dir))
    assert again.status_code == 409, again.text
    assert again.json()["detail"].startswith(f"HF request {req['id']} is already answered (status ")
    assert again.json()["detail"].endswith("): its results are stored; nothing was changed")
    assert answered_state(client, settings, req) == before

    # the study resumed: its next point is a new request; answer it too
    second = pending_request(client, h, sid, not_in=(req["id"],))
    assert second["design"]["controller"] != req["design"]["controller"]
    # the first design point's files offered for the second one: refused (one run, one design point)
    reuse = [("files", (c2["expected_files"][1], stand_in_run(c1, req["design"]["controller"]).read_bytes()))
             for c1, c2 in zip(req["cases"], second["cases"])]
    r = client.post(second["results_url"], headers=h, files=reuse)
    assert r.status_code == 422, r.text
    assert f"{second['cases'][0]['expected_files'][1]}: the same file (sha256" in r.json()["detail"]
    assert "already answers evaluation" in r.json()["detail"] and "at another design point" in r.json()["detail"]
    r = client.post(second["results_url"], headers=h, files=answer_files(second, openfast_dir))
    assert r.status_code == 200, r.text
    done = wait_for(client, h, sid, lambda b: b["status"] in TERMINAL)
    assert done["status"] == "done", done
    opt = client.get(f"/v1/studies/{sid}/optimum", headers=h).json()
    assert opt["n_hf"] == 2 and opt["fidelity"] == "high" and set(opt["x"]) == {"omega_pc", "zeta_pc"}

    # the HF evaluation rows: the uploads' per-case metrics, with their time series
    evs = client.get(f"/v1/studies/{sid}/evaluations", headers=h).json()["data"]
    assert len(evs) == 4 and all(e["state"] == "done" and e["backend"] == "external" for e in evs)
    assert all(e["backend_version"] == "openfast-5.0.0" and e["has_timeseries"] for e in evs)
    from dfsm_core.io import read_run
    from dfsm_core.metrics import damage_equivalent_load

    c14 = next(c for c in req["cases"] if c["seed"] == 14001)
    run = read_run(stand_in_run(c14, req["design"]["controller"])).trim(100.0)
    del_14 = damage_equivalent_load(run["twr_bs_my"], run.dt, m=4.0)
    row_14 = next(e for e in evs if e["load_case"]["seed"] == 14001)
    assert row_14["metrics"]["del"] == pytest.approx(del_14, rel=1e-9), "the DEL of the uploaded run"
    assert row_14["metrics"]["ptfm_pitch_max"] == pytest.approx(np.degrees(run["ptfm_pitch"].max()), rel=1e-9)
    ts = client.get(f"/v1/evaluations/{row_14['id']}/timeseries?signals=gen_speed&every=100", headers=h).json()
    assert ts["time"][-1] == pytest.approx(400.0, abs=2.5)
    statuses = {x["id"]: x["status"] for x in client.get(f"/v1/studies/{sid}/hf-requests", headers=h).json()["data"]}
    assert statuses == {req["id"]: "done", second["id"]: "done"}, "both requests consumed by the study"
    assert client.get("/v1/hf-requests?status=pending", headers=h).json()["count"] == 0


def test_a_point_that_cannot_be_requested_fails_its_rows_not_the_service(client, make_team):
    """The ROSCO tuning refuses omega_pc above 0.3 rad/s: no bundle can be made for x0, so its rows
    fail with the reason (no request is published) and the study fails as a reference study would."""
    team = make_team("acme")
    spec = {**copy.deepcopy(EXTERNAL), "variables": [{"name": "omega_pc", "lower": 0.3, "upper": 0.5, "x0": 0.4}]}
    sid = client.post("/v1/studies", json={"spec": spec}, headers=team.headers).json()["id"]
    body = wait_for(client, team.headers, sid, lambda b: b["status"] in TERMINAL)
    assert body["status"] == "failed", body
    assert body["error"].startswith("high-fidelity evaluation failed at x0: load case w12_s12001: HF request not "
                                    "published: x_c[0] omega_pc = 0.4 [rad/s] is outside its bounds [0.1, 0.3]")
    assert client.get("/v1/hf-requests", headers=team.headers).json() == {"data": [], "count": 0}
    evs = client.get(f"/v1/studies/{sid}/evaluations", headers=team.headers).json()["data"]
    assert len(evs) == 2 and all(e["state"] == "failed" for e in evs)


# ------------------------------------------------------------------ bad uploads
def _out_without(path: Path, drop: str, mean_wind: float) -> bytes:
    """A complete 400 s OpenFAST text output of the case without the channel ``drop``."""
    from dfsm_core.io import write_openfast_text

    t = np.arange(0.0, 400.0 + 1e-9, 0.025)
    chans = {"Wind1VelX": mean_wind + np.sin(t), "GenTq": np.full_like(t, 1.9e4), "BldPitch1": np.full_like(t, 8.0),
             "Wave1Elev": np.sin(t), "PtfmSurge": np.full_like(t, 15.0), "PtfmPitch": np.full_like(t, 2.0),
             "TTDspFA": np.full_like(t, 0.3), "GenSpeed": np.full_like(t, 7.56), "GenPwr": np.full_like(t, 1.5e4),
             "TwrBsMyt": np.full_like(t, 2e5), "NcIMUTAxs": np.cos(t), "NcIMURAys": np.cos(t)}
    chans.pop(drop)
    write_openfast_text(path, t, chans, {})
    return path.read_bytes()


def test_bad_uploads_are_4xx_naming_the_problem_and_store_nothing(client, settings, external_study, openfast_dir,
                                                                   tmp_path):
    team, sid = external_study
    h = team.headers
    req = pending_request(client, h, sid)
    c12, c14 = req["cases"]
    n12, n14 = c12["expected_files"][1], c14["expected_files"][1]
    ctrl = req["design"]["controller"]
    run12 = stand_in_run(c12, ctrl).read_bytes()
    run14 = stand_in_run(c14, ctrl).read_bytes()
    rec14 = (openfast_dir / "U14_S14001.outb").read_bytes()
    b14 = c14["expected_files"][0]
    no_twr = _out_without(tmp_path / "x.out", "TwrBsMyt", 14.0)
    rejected = f"upload for HF request {req['id']} rejected, nothing accepted:\n  "
    cases = [
        ("missing channel", [("files", (n12, run12)), ("files", (c14["expected_files"][1], no_twr))], 422,
         [rejected, f"{c14['expected_files'][1]} (case {c14['case_id']}): ", "TwrBsMyt"]),
        ("truncated", [("files", (n12, run12)), ("files", (b14, rec14[: len(rec14) * 6 // 10]))], 422,
         [rejected, f"{b14} (case {c14['case_id']}): ", "truncated OpenFAST binary file"]),
        ("wrong case", [("files", (n12, run12)), ("files", (n14, run12))], 422,
         [rejected, f"{n14} (case {c14['case_id']}): channel Wind1VelX has mean 12", "the case's mean wind is "
                    "14 m/s (a file of another case?)"]),
        ("not the bundle's inputs", [("files", (n12, run12)), ("files", (b14, rec14))], 422,
         [rejected, f"{b14} (case {c14['case_id']}): channel Wind1VelX does not match the bundle's wind of this "
                    "case (correlation", f"{b14} (case {c14['case_id']}): channel Wave1Elev does not match"]),
        ("wrong name", [("files", (n12, run12)), ("files", ("U14_S14001.outb", rec14))], 422,
         [rejected, "U14_S14001.outb: not a file name this request expects", f"missing case(s) {c14['case_id']}"]),
        ("a case missing", [("files", (n12, run12))], 422, [rejected, f"missing case(s) {c14['case_id']}"]),
        ("twice", [("files", (n12, run12)), ("files", (n12, run12)), ("files", (n14, run14))], 422,
         [f"{n12}: uploaded more than once in this request; send one file per case"]),
        ("no files", [("other", (n12, run12))], 422, ["file part in field 'other'; send the files in the field 'files'"]),
    ]
    before = snapshot(client, settings, req["id"])
    for label, files, code, parts in cases:
        r = client.post(req["results_url"], headers=h, files=files)
        assert r.status_code == code, (label, r.text)
        detail = r.json()["detail"]
        for part in parts:
            assert part in detail, (label, detail)
        assert ".staging" not in detail, "messages name the uploaded files, not where they were staged"
        assert snapshot(client, settings, req["id"]) == before, f"{label}: nothing may be stored"
    r = client.post(req["results_url"], headers={**h, "Content-Type": "application/json"}, content=b"{}")
    assert r.status_code == 415 and r.json()["detail"].startswith("expected a multipart/form-data upload")
    assert snapshot(client, settings, req["id"]) == before
    assert client.get(f"/v1/studies/{sid}", headers=h).json()["status"] == "awaiting_hf"
    # and a good upload is still accepted afterwards
    r = client.post(req["results_url"], headers=h, files=[("files", (n12, run12)), ("files", (n14, run14))])
    assert r.status_code == 200, r.text


def test_oversized_upload_is_413_and_stores_nothing(db_url, tmp_path, make_team, openfast_dir):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.store.settings import Settings

    settings = Settings(database_url=db_url, artifact_dir=tmp_path / "artifacts", api_key_pepper=TEST_PEPPER,
                        env="test", redis_url=None, max_upload_bytes=1_000_000)
    team = make_team("acme")
    with TestClient(create_app(settings)) as client:
        sid = client.post("/v1/studies", json={"spec": EXTERNAL}, headers=team.headers).json()["id"]
        req = pending_request(client, team.headers, sid)
        before = snapshot(client, settings, req["id"])
        r = client.post(req["results_url"], headers=team.headers, files=answer_files(req, openfast_dir))
        assert (r.status_code, problem(r)) == (413, {
            "detail": "Upload too large: the files of one request may total at most 1 MB "
                      "(DFSM_MAX_UPLOAD_BYTES=1000000)"})
        assert snapshot(client, settings, req["id"]) == before


# ------------------------------------------------------------------ team isolation
def test_another_teams_hf_requests_are_404(client, settings, external_study, make_team, openfast_dir):
    team, sid = external_study
    req = pending_request(client, team.headers, sid)
    other = make_team("globex")
    b = other.headers
    before = snapshot(client, settings, req["id"])
    for method, url, kw in [("get", f"/v1/hf-requests/{req['id']}", {}),
                            ("get", f"/v1/hf-requests/{req['id']}/bundle", {}),
                            ("post", f"/v1/hf-requests/{req['id']}/results", {"files": answer_files(req, openfast_dir)})]:
        r = getattr(client, method)(url, headers=b, **kw)
        assert (r.status_code, problem(r)) == (404, NOT_FOUND), url
        missing = url.replace(f"/hf-requests/{req['id']}", "/hf-requests/999999")
        r = getattr(client, method)(missing, headers=team.headers, **kw)
        assert (r.status_code, problem(r)) == (404, NOT_FOUND), missing
        assert getattr(client, method)(url, **kw).status_code == 401
    r = client.get(f"/v1/studies/{sid}/hf-requests", headers=b)
    assert (r.status_code, problem(r)) == (404, {"detail": "Study not found"})
    r = client.get(f"/v1/hf-requests?study_id={sid}", headers=b)
    assert (r.status_code, problem(r)) == (404, {"detail": "Study not found"})
    assert client.get("/v1/hf-requests", headers=b).json() == {"data": [], "count": 0}
    assert client.get("/v1/hf-requests?status=pending", headers=b).json() == {"data": [], "count": 0}
    assert snapshot(client, settings, req["id"]) == before, "the other team's attempts changed nothing"
    assert client.get(f"/v1/hf-requests/{req['id']}", headers=team.headers).json()["status"] == "pending"


# ------------------------------------------------------------------ the CLI of HPC users
def test_cli_pull_and_push_answer_a_request(client, external_study, openfast_dir, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from service import cli_hf
    from service.cli import app

    team, sid = external_study
    req = pending_request(client, team.headers, sid)

    class _Client:  # the CLI's HTTP client, pointed at the test app
        def __init__(self, url, key):
            assert url == "http://hpc-gateway:8000" and key == team.key
            self.c = client

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def get(self, path, **kw):
            return self.c.get(path, headers=team.headers, **kw)

        def post(self, path, **kw):
            return self.c.post(path, headers=team.headers, **kw)

        def stream(self, method, path, **kw):
            return self.c.stream(method, path, headers=team.headers, **kw)

    monkeypatch.setattr(cli_hf, "_client", _Client)
    monkeypatch.setenv("DFSM_URL", "http://hpc-gateway:8000")
    monkeypatch.setenv("DFSM_API_KEY", team.key)
    runner = CliRunner()
    r = runner.invoke(app, ["hf", "list"], catch_exceptions=False)
    assert r.exit_code == 0 and r.stdout.split() == [str(req["id"])]
    r = runner.invoke(app, ["hf", "pull", str(req["id"]), "-o", str(tmp_path)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    unpacked = Path(r.stdout.strip())
    assert unpacked == tmp_path / f"hf_request_{req['id']}"
    manifest = json.loads((unpacked / "manifest.json").read_text())
    assert manifest["request_id"] == str(req["id"]) and (unpacked / "DISCON.IN").is_file()
    assert (tmp_path / f"hf_request_{req['id']}.zip").is_file()
    # push: one file per case, named as the manifest says
    runs = tmp_path / "runs"
    runs.mkdir()
    for c in manifest["cases"]:
        shutil.copyfile(stand_in_run(c, manifest["design"]["controller"]), runs / c["expected_files"][1])
    r = runner.invoke(app, ["hf", "push", str(req["id"]), str(runs / manifest["cases"][0]["expected_files"][1])],
                      catch_exceptions=False)
    assert r.exit_code == 2 and "missing case(s)" in r.output, "the server's message, exit code 2"
    r = runner.invoke(app, ["hf", "push", str(req["id"]), *[str(p) for p in sorted(runs.iterdir())]],
                      catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == "uploaded"
    r = runner.invoke(app, ["hf", "push", str(req["id"]), *[str(p) for p in sorted(runs.iterdir())]],
                      catch_exceptions=False)
    assert r.exit_code == 2 and "is already answered" in r.output
    r = runner.invoke(app, ["hf", "push", str(req["id"]), "--runs-dir", str(openfast_dir)], catch_exceptions=False)
    assert r.exit_code == 2 and "no U12_W12001.outb or U12_W12001.out" in r.output, "no reference run answers it"
    nxt = pending_request(client, team.headers, sid, not_in=(req["id"],))
    # --runs-dir: the runs named by their run names (U14_W14001.out), sent as <case_id>.out
    by_run = tmp_path / "by_run"
    by_run.mkdir()
    for c in nxt["cases"]:
        shutil.copyfile(stand_in_run(c, nxt["design"]["controller"]), by_run / f"{c['run_name']}.out")
    r = runner.invoke(app, ["hf", "push", str(nxt["id"]), "--runs-dir", str(by_run)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert wait_for(client, team.headers, sid, lambda b: b["status"] in TERMINAL)["status"] == "done"


# ------------------------------------------------------------------ the openfast backend
@pytest.fixture
def fake_openfast(tmp_path, monkeypatch):
    """The stand-in executable (a copy of tests/fixtures/fake_openfast.py): the reference plant in
    closed loop with the compiled ROSCO and the DISCON.IN the case deck names."""
    exe = tmp_path / "bin" / "openfast"
    exe.parent.mkdir()
    shutil.copyfile(FAKE, exe)
    exe.chmod(0o755)
    monkeypatch.setenv("FAKE_OPENFAST_MODE", "ok")
    monkeypatch.setenv("FAKE_OPENFAST_MODEL", "reference")
    monkeypatch.delenv("DFSM_OPENFAST", raising=False)
    return exe


@pytest.fixture
def deck_fst(shared_data) -> Path:
    p = shared_data / "openfast-deck" / "IEA-15-240-RWT-UMaineSemi" / "IEA-15-240-RWT-UMaineSemi.fst"
    if not p.is_file():
        pytest.skip(f"OpenFAST deck not found at {p}")
    return p


def _allow(client, settings, *folders) -> None:
    """The operator allows spec files under ``folders`` (DFSM_SPEC_FILE_ROOTS)."""
    roots = os.pathsep.join(str(f) for f in folders)
    client.app.state.settings = settings.model_copy(update={"spec_file_roots": roots})


def test_openfast_study_runs_the_executable_per_case_and_finishes(client, settings, make_team, fake_openfast,
                                                                   deck_fst):
    _allow(client, settings, deck_fst.parent.parent, fake_openfast.parent)
    team = make_team("acme")
    h = team.headers
    spec = {**copy.deepcopy(EXTERNAL), "name": "openfast_hf",
            "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 30, "transient": 10},
            "hf": {"backend": "openfast", "deck": str(deck_fst), "executable": str(fake_openfast),
                   "time_limit_s": 300}}
    r = client.post("/v1/studies", json={"spec": spec}, headers=h)
    assert r.status_code == 201, r.text
    assert r.json()["spec"]["hf"]["deck"] == str(deck_fst.resolve()) and r.json()["spec"]["hf"]["time_limit_s"] == 300
    sid = r.json()["id"]
    body = wait_for(client, h, sid, lambda b: b["status"] in TERMINAL, timeout=300)
    assert body["status"] == "done", body
    opt = client.get(f"/v1/studies/{sid}/optimum", headers=h).json()
    assert opt["n_hf"] == 2 and np.isfinite(opt["objective"])
    evs = client.get(f"/v1/studies/{sid}/evaluations", headers=h).json()["data"]
    assert len(evs) == 2 and all(e["state"] == "done" and e["backend"] == "openfast" for e in evs)
    assert evs[0]["design_point"] != evs[1]["design_point"]
    assert evs[0]["metrics"]["del"] != evs[1]["metrics"]["del"], "each run used its design point's DISCON.IN"
    assert all(e["backend_version"].startswith("openfast-5.0.0-fake+deck-") and e["has_timeseries"] for e in evs)
    assert client.get("/v1/hf-requests", headers=h).json()["count"] == 0, "an immediate backend publishes nothing"
    with client.app.state.db.sessions() as s:
        rows = s.scalars(select(Evaluation)).all()
        for row in rows:  # the OpenFAST output and log are kept as artifacts; the case folder is gone
            out = settings.artifact_dir / row.artifacts["output"]
            assert out.suffix == ".out" and out.stat().st_size > 0
            assert (settings.artifact_dir / row.artifacts["log"]).is_file()
    staging = settings.artifact_dir / ".staging"
    assert not any(staging.iterdir()), "run folders are removed"


def test_openfast_spec_problems_are_422_naming_the_field(client, settings, make_team, tmp_path, deck_fst):
    _allow(client, settings, deck_fst.parent.parent, tmp_path)
    h = make_team("acme").headers
    base = copy.deepcopy(EXTERNAL)
    for hf, detail in [
        ({"backend": "openfast"}, "hf.deck: required with backend 'openfast': the path of the OpenFAST template "
                                  "deck (.fst) the case decks are written from"),
        ({"backend": "openfast", "deck": str(tmp_path / "none.fst")},
         f"hf.deck: file '{tmp_path / 'none.fst'}' not found"),
        ({"backend": "openfast", "deck": str(deck_fst), "time_limit_s": 0}, "hf.time_limit_s: must be > 0; got 0"),
        ({"backend": "nastran"}, "hf.backend: must be one of ['reference', 'openfast', 'external']; got 'nastran'"),
        ({"backend": "external", "executable": "openfast"},
         "hf.executable: only with backend 'openfast'; this study's backend is 'external'"),
    ]:
        r = client.post("/v1/studies", json={"spec": {**base, "hf": hf}}, headers=h)
        assert (r.status_code, problem(r)) == (422, {"detail": detail}), hf
    assert row_counts(client.app.state.db.engine, "studies") == {"studies": 0}


# ------------------------------------------------------------------ with a real Celery worker
def test_external_study_with_a_celery_worker_on_redis_and_postgresql(stack, api, workers, openfast_dir):
    """The same workflow with ``REDIS_URL`` set: control steps (which publish the requests) run in a
    ``celery worker`` process; the upload route resumes the study with a Celery message."""
    from .test_worker import new_team, submit

    _, h = new_team(stack, "external")
    workers()
    sid = submit(api, h, EXTERNAL)
    first = pending_request(api, h, sid)
    assert api.get(first["bundle_url"], headers=h).status_code == 200, "the worker's bundle, served by the API"
    r = api.post(first["results_url"], headers=h, files=answer_files(first, openfast_dir))
    assert r.status_code == 200, r.text
    second = pending_request(api, h, sid, not_in=(first["id"],))
    r = api.post(second["results_url"], headers=h, files=answer_files(second, openfast_dir))
    assert r.status_code == 200, r.text
    body = wait_for(api, h, sid, lambda b: b["status"] in TERMINAL, timeout=120)
    assert body["status"] == "done", body
    assert api.get(f"/v1/studies/{sid}/optimum", headers=h).json()["n_hf"] == 2
