"""The ``dfsm`` client commands against a real uvicorn server (HTTP on a local port), on SQLite
and PostgreSQL: submit (the YAML file as it is) and wait, studies list/show/cancel/resume/delete,
optimum (with its x0 baseline), pareto, evaluations as CSV with units, datasets upload, models
fit/download/upload/show, key list/revoke, --version. The studies run in the server's
in-process executor."""
from __future__ import annotations

import csv
import json
import socket
import threading
import time

import httpx
import pytest
from typer.testing import CliRunner

from service.cli import app as cli

TINY = """\
name: client_tiny
kind: controller
fidelity: multi
variables:
  - {name: omega_pc, lower: 0.1, upper: 0.3, x0: 0.18}
  - {name: zeta_pc, lower: 0.6, upper: 3.0, x0: 2.2}
objectives: [del_t]
constraints:
  - {name: overspeed_ratio, upper: 1.25}
load_cases: {mean_winds: [14], seeds: 1, duration: 120, transient: 30}
dfsm:
  build: {fit: {transient: 30, min_duration: 30}}
optimizer:
  trust_region: {max_iter: 1, lf_maxiter: 3, lf_fd_scheme: forward}
"""


@pytest.fixture
def server(settings):
    """``dfsm serve``'s app on a free local port, in a thread; yields its URL."""
    import uvicorn

    from service.app import create_app

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    deadline = time.time() + 30
    while not srv.started:
        assert time.time() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    srv.should_exit = True
    th.join(timeout=30)


@pytest.fixture
def dfsm(server, make_team, monkeypatch):
    team = make_team("acme")
    monkeypatch.setenv("DFSM_URL", server)
    monkeypatch.setenv("DFSM_API_KEY", team.key)
    runner = CliRunner()

    def run(*args, code=0):
        r = runner.invoke(cli, [str(a) for a in args], catch_exceptions=False)
        assert r.exit_code == code, f"dfsm {' '.join(map(str, args))}: exit {r.exit_code}\n{r.output}"
        return r

    run.team = team
    run.url = server
    return run


def _api(dfsm, path):
    r = httpx.get(dfsm.url + path, headers=dfsm.team.headers, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


def test_version():
    r = CliRunner().invoke(cli, ["--version"])
    assert r.exit_code == 0 and r.stdout.startswith("dfsm 0.") and "dfsm_core" in r.stdout


def test_submit_wait_then_read_and_delete_the_study(dfsm, tmp_path):
    study = tmp_path / "tiny.yaml"
    study.write_text(TINY)
    r = dfsm("submit", study, "--wait", "--interval", "0.5")
    sid = int(r.stdout.split()[0])
    assert "optimum of study" in r.stdout and "baseline x0" in r.stdout
    st = _api(dfsm, f"/v1/studies/{sid}")
    assert st["status"] == "done" and st["spec"]["name"] == "client_tiny", "the YAML went as it is"

    opt_api = _api(dfsm, f"/v1/studies/{sid}/optimum")
    opt_cli = json.loads(dfsm("optimum", sid, "--json").stdout)
    assert opt_cli == opt_api
    assert opt_api["baseline"]["x"] == {"omega_pc": 0.18, "zeta_pc": 2.2}
    assert opt_api["improvement"] == pytest.approx(
        (opt_api["baseline"]["objective"] - opt_api["objective"]) / opt_api["baseline"]["objective"])

    listed = json.loads(dfsm("studies", "list", "--json").stdout)
    assert [s["id"] for s in listed["data"]] == [sid]
    assert f"study {sid} done" in dfsm("studies", "show", sid).stdout
    assert json.loads(dfsm("pareto", sid, "--json").stdout) == {"data": [], "count": 0}

    # evaluations as CSV: one row per evaluation, the units in the headers
    target = tmp_path / "ev.csv"
    dfsm("evaluations", sid, "--csv", "-o", target)
    rows = list(csv.reader(target.open()))
    evs = _api(dfsm, f"/v1/studies/{sid}/evaluations")
    assert len(rows) - 1 == evs["count"] > 0
    head = rows[0]
    assert {"omega_pc [rad/s]", "zeta_pc [-]", "mean_wind [m/s]", "del [N m]", "gen_speed_std [rad/s]",
            "power_mean [W]"} <= set(head)
    first = dict(zip(head, rows[1]))
    assert float(first["del [N m]"]) == pytest.approx(evs["data"][0]["metrics"]["del"])
    assert "del [N m]" in " ".join(dfsm("evaluations", sid).stdout.split())

    # delete: 204; then it is gone (a 404 as exit 2 with the server's detail)
    dfsm("studies", "delete", sid)
    gone = dfsm("studies", "show", sid, code=2)
    assert "404: Study not found" in gone.output
    assert _api(dfsm, "/v1/evaluations")["count"] == evs["count"], "the team's HF cache stays"


def test_cancel_resume_and_delete_refused_while_running(dfsm, tmp_path):
    study = tmp_path / "tiny.yaml"
    study.write_text(TINY.replace("duration: 120", "duration: 600"))
    sid = int(dfsm("submit", study).stdout.strip())
    refused = dfsm("studies", "delete", sid, code=2)
    assert "409" in refused.output and "cancel it first" in refused.output
    r = dfsm("studies", "cancel", sid)
    assert f"study {sid}: cancelled" in r.output
    dfsm("studies", "resume", sid)
    assert _api(dfsm, f"/v1/studies/{sid}")["status"] in ("queued", "running", "awaiting_hf")
    dfsm("studies", "cancel", sid)
    deadline = time.time() + 120
    while True:  # cancellation is cooperative: delete once the step in flight let go
        r = CliRunner().invoke(cli, ["studies", "delete", str(sid)])
        if r.exit_code == 0:
            break
        assert time.time() < deadline, r.output
        time.sleep(1)


def test_yaml_body_errors_name_the_body(dfsm):
    h = {**dfsm.team.headers, "Content-Type": "application/yaml"}
    bad = httpx.post(dfsm.url + "/v1/studies", content=b"name: [unclosed", headers=h)
    assert bad.status_code == 422 and bad.json()["detail"].startswith("body: not valid YAML")
    bomb = b"a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\nc: [*b, *b, *b, *b, *b]\n"
    refused = httpx.post(dfsm.url + "/v1/studies", content=bomb, headers=h)
    assert refused.status_code == 422 and "aliases" in refused.json()["detail"], "no alias expansion"
    scalar = httpx.post(dfsm.url + "/v1/studies", content=b"just text", headers=h)
    assert scalar.status_code == 422 and "must be a mapping" in scalar.json()["detail"]
    field = httpx.post(dfsm.url + "/v1/studies", content=TINY.replace("lower: 0.1, upper: 0.3",
                                                                      "lower: 0.3, upper: 0.1").encode(), headers=h)
    assert field.status_code == 422 and "variables[0].lower" in field.json()["detail"]


def test_datasets_models_and_keys(dfsm, tmp_path):
    from dfsm_core.dfsm import DFSM

    dfsm("example-data", tmp_path / "ex", "--duration", "300")
    files = sorted((tmp_path / "ex").glob("*.csv"))
    ds = int(dfsm("datasets", "upload", *files, "--name", "known").stdout.strip())
    assert _api(dfsm, f"/v1/datasets/{ds}")["name"] == "known"
    spec = tmp_path / "fit.yaml"
    spec.write_text("margin: 0.002\n")
    r = dfsm("models", "fit", ds, "--spec", spec, "--wait", "--interval", "0.3")
    mid = int(r.stdout.strip())
    assert f"model {mid} " in r.output and ": done" in r.output
    target = tmp_path / "m.dfsm.npz"
    dfsm("models", "download", mid, "-o", target)
    model = DFSM.load(target)
    assert model.fingerprint() == _api(dfsm, f"/v1/models/{mid}")["fingerprint"]

    up = int(dfsm("models", "upload", target, "--name", "mine").stdout.strip())
    shown = json.loads(dfsm("models", "show", up, "--json").stdout)
    assert shown["status"] == "done" and shown["name"] == "mine" and shown["fingerprint"] == model.fingerprint()
    assert shown["summary"]["winds"] == pytest.approx(list(model.winds))
    junk = tmp_path / "junk.dfsm.npz"
    junk.write_bytes(b"not a model")
    bad = dfsm("models", "upload", junk, code=2)
    assert "422" in bad.output and "junk.dfsm.npz: not a DFSM model file" in bad.output

    # keys: list, revoke a second one over HTTP
    extra = httpx.post(dfsm.url + "/v1/teams/me/keys", headers=dfsm.team.headers, json={"label": "ci"}).json()
    lines = dfsm("key", "list").stdout.strip().splitlines()
    assert len(lines) == 2 and all(line.endswith("active") for line in lines)
    dfsm("key", "revoke", extra["id"])
    lines = dict(line.split("\t", 1) for line in dfsm("key", "list").stdout.strip().splitlines())
    assert lines[str(extra["id"])].endswith("revoked")
