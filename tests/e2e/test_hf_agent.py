"""``dfsm hf agent`` with the real OpenFAST (``../shared/bin``) against a real ``dfsm serve``.

An ``external`` study (one 20 s case) publishes an HF request; the agent (a subprocess) pulls
it, writes the case deck from the template deck and the bundle's DISCON.IN, submits the job
script (``sh {script}``: OpenFAST in its own session) and is killed with SIGKILL while OpenFAST
runs. A new agent on the same folder waits for that job instead of starting it again, then
uploads the output; the service checks it (the bundle's wind and waves) and the study finishes.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.shared_data

SPEC = {
    "name": "agent", "kind": "controller", "fidelity": "high",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18}],
    "load_cases": {"mean_winds": [14], "seeds": 1, "duration": 20, "transient": 5},
    "hf": {"backend": "external", "version": "openfast-5.0.0"},
    "optimizer": {"single": {"max_evals": 1}},
}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout: float, what: str, step: float = 0.2):
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(step)


def test_agent_runs_openfast_survives_a_kill_and_never_runs_a_case_twice(tmp_path, openfast_exe, openfast_deck):
    env = {**os.environ, "DATABASE_URL": f"sqlite:///{tmp_path / 'dfsm.db'}", "DFSM_ARTIFACT_DIR": str(tmp_path / "art"),
           "DFSM_ENV": "development", "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("REDIS_URL", None)
    env.pop("DFSM_REDIS_URL", None)
    cli = [sys.executable, "-m", "service.cli"]
    subprocess.run(cli + ["db", "upgrade"], cwd=ROOT, env=env, check=True, capture_output=True)
    key = subprocess.run(cli + ["team", "create", "hpc"], cwd=ROOT, env=env, check=True,
                         capture_output=True, text=True).stdout.strip().splitlines()[-1]
    port = _port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(cli + ["serve", "--host", "127.0.0.1", "--port", str(port)], cwd=ROOT, env=env,
                              stdout=open(tmp_path / "serve.log", "w"), stderr=subprocess.STDOUT)
    agents: list[subprocess.Popen] = []
    h = {"Authorization": f"Bearer {key}"}
    try:
        def up():
            try:
                return httpx.get(f"{url}/v1/studies", headers=h, timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        _wait(up, 90, "the server")
        r = httpx.post(f"{url}/v1/studies", json={"spec": SPEC}, headers=h, timeout=30)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        _wait(lambda: httpx.get(f"{url}/v1/hf-requests?status=pending", headers=h).json()["count"] == 1, 120,
              "the HF request")
        work = tmp_path / "agent"
        agent_env = {**env, "DFSM_URL": url, "DFSM_API_KEY": key}
        argv = cli + ["hf", "agent", "--work", str(work), "--deck", str(openfast_deck), "--openfast",
                      str(openfast_exe), "--poll", "0.5", "--once"]

        def start(log: str) -> subprocess.Popen:
            p = subprocess.Popen(argv, cwd=ROOT, env=agent_env, stdout=subprocess.PIPE,
                                 stderr=open(tmp_path / log, "w"), text=True)
            agents.append(p)
            return p

        first = start("agent1.log")
        started = _wait(lambda: next(iter(work.glob("request_*/cases/**/*.started")), None), 180, "the OpenFAST job",
                        step=0.05)
        job_pid = int(started.read_text())
        first.send_signal(signal.SIGKILL)  # the agent dies; its job (own session) runs on
        first.wait(timeout=10)
        os.kill(job_pid, 0)  # still running
        second = start("agent2.log")
        out, _ = second.communicate(timeout=600)
        assert second.returncode == 0, (tmp_path / "agent2.log").read_text()[-3000:]
        rid = int(next(iter(work.glob("request_*"))).name.split("_")[1])
        assert out.split() == [str(rid), "pushed"]
        state = json.loads((work / f"request_{rid}" / "agent.json").read_text())
        assert state["status"] == "pushed" and list(state["runs"].values()) == [1], state  # submitted once
        assert "submitted" not in (tmp_path / "agent2.log").read_text(), "the restarted agent ran the case again"
        case_dir = started.parent
        assert int(case_dir.joinpath(started.name).read_text()) == job_pid, "the job was never started again"
        assert "OpenFAST terminated normally" in started.with_suffix(".log").read_text(errors="replace")
        # the service took the output (its checks include the bundle's wind and waves) and the study finished
        def finished():
            b = httpx.get(f"{url}/v1/studies/{sid}", headers=h).json()
            return b if b["status"] in ("done", "failed") else None

        body = _wait(finished, 120, "the study")
        assert body["status"] == "done", body
        req = httpx.get(f"{url}/v1/hf-requests/{rid}", headers=h).json()
        assert req["status"] in ("uploaded", "done") and req["uploads"][0]["file"].endswith(".outb")
        # a third agent has nothing to do
        third = start("agent3.log")
        out, _ = third.communicate(timeout=120)
        assert third.returncode == 0 and out.strip() == ""
    finally:
        for p in agents:
            if p.poll() is None:
                p.kill()
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
