"""Real Celery workers (subprocesses) on real Redis and PostgreSQL.

Studies are submitted over HTTP (TestClient with ``REDIS_URL`` set: the API sends Celery
messages) and run by ``celery -A workers.celery_app worker -Q control,lofi,hifi -c 1
--pool=solo`` processes. Workers are killed with SIGKILL in the middle of an HF task and in
the middle of a control step; a new worker must finish the study with the optimum of an
uninterrupted run, losing no evaluation and storing none twice.

Isolation: one fresh PostgreSQL database per session (dropped at the end) and one Redis key
prefix per session (``DFSM_REDIS_KEY_PREFIX``), so the tests share nothing with any other
Redis user. When Redis or PostgreSQL is not reachable the tests FAIL, saying how to start it.

Timing knobs of the workers (environment): heartbeat 1 s, claims stale after 4 s, sweeper
every 1 s. ``DFSM_TEST_SLOW_STAGES`` makes a worker sleep inside a stage (so that the kill
lands there); ``DFSM_TEST_FAIL_STAGES`` makes a stage raise.
"""
from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
import warnings
from pathlib import Path

import pytest
from sqlalchemy import func, select, text

from service.store.settings import Settings
from service.store import repository as repo
from service.store.models import Evaluation, Study
from service.store.schema import upgrade
from service.store.session import make_engine, make_session_factory, session_scope

from .conftest import TEST_PEPPER
from .test_studies_api import TINY

REDIS_URL = os.environ.get("DFSM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
REDIS_START_HINT = ('redis-server --daemonize yes --bind 127.0.0.1 -::1 --port 6379 --save "" --appendonly no '
                    '--dir /var/lib/redis --logfile /var/log/redis/ci.log')
ROOT = Path(__file__).resolve().parents[2]
WORKER_ENV = {"DFSM_HEARTBEAT_S": "1", "DFSM_STALE_AFTER_S": "4", "DFSM_SWEEP_INTERVAL_S": "1",
              "DFSM_MAX_ATTEMPTS": "3", "DFSM_ENV": "test", "DFSM_API_KEY_PEPPER": TEST_PEPPER}
TERMINAL = ("done", "failed", "cancelled")

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient


# ------------------------------------------------------------------ infrastructure
@pytest.fixture(scope="module")
def redis_prefix():
    import redis

    try:
        redis.Redis.from_url(REDIS_URL, socket_connect_timeout=3).ping()
    except Exception as exc:  # noqa: BLE001
        pytest.fail(f"Redis is not reachable at {REDIS_URL}: {exc}\nThe worker tests need a real Redis (they fail, "
                    f"never skip); start it with\n    {REDIS_START_HINT}\nor point DFSM_TEST_REDIS_URL at one.",
                    pytrace=False)
    prefix = f"dfsm_test_{uuid.uuid4().hex[:8]}:"
    yield prefix
    r = redis.Redis.from_url(REDIS_URL)
    for key in r.scan_iter(f"{prefix}*"):
        r.delete(key)


@pytest.fixture(scope="module")
def stack(redis_prefix, pg_server, tmp_path_factory):
    """A migrated PostgreSQL database, an artifact folder, and the environment workers run with."""
    url = pg_server.create("w")
    upgrade(url)
    art = tmp_path_factory.mktemp("worker-artifacts")
    env = {**os.environ, **WORKER_ENV, "DATABASE_URL": url, "REDIS_URL": REDIS_URL,
           "DFSM_REDIS_KEY_PREFIX": redis_prefix, "DFSM_ARTIFACT_DIR": str(art),
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    env.pop("DFSM_TEST_SLOW_STAGES", None)
    env.pop("DFSM_TEST_FAIL_STAGES", None)
    engine = make_engine(url)
    yield {"url": url, "artifacts": art, "env": env, "engine": engine, "sessions": make_session_factory(engine),
           "logs": tmp_path_factory.mktemp("worker-logs")}
    engine.dispose()


class Worker:
    """One ``celery worker`` subprocess (solo pool, all queues)."""

    count = 0

    def __init__(self, stack, **extra_env):
        Worker.count += 1
        self.name = f"w{Worker.count}"
        self.log = stack["logs"] / f"{self.name}.log"
        env = {**stack["env"], **{k: str(v) for k, v in extra_env.items()}}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "workers.celery_app", "worker", "-Q", "control,lofi,hifi",
             "-c", "1", "--pool=solo", "-n", f"{self.name}@%h", "--loglevel=INFO", "--without-mingle",
             "--without-gossip"],
            cwd=str(ROOT), env=env, stdout=open(self.log, "w"), stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while "ready." not in self.log.read_text():
            assert self.proc.poll() is None, f"worker {self.name} exited: {self.log.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"worker {self.name} not ready: {self.log.read_text()[-3000:]}"
            time.sleep(0.1)

    def kill(self) -> None:
        """SIGKILL: no shutdown, no acknowledgement, no cleanup."""
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture
def workers(stack):
    started: list[Worker] = []

    def start(**extra_env) -> Worker:
        w = Worker(stack, **extra_env)
        started.append(w)
        return w

    yield start
    for w in started:
        w.stop()


@pytest.fixture(scope="module")
def api(stack, redis_prefix):
    """The API on the same database and broker (messages go to the worker subprocesses)."""
    from service.app import create_app
    from service.store.worker_settings import get_worker_settings

    mp = pytest.MonkeyPatch()
    mp.setenv("DFSM_REDIS_KEY_PREFIX", redis_prefix)
    get_worker_settings.cache_clear()
    settings = Settings(database_url=stack["url"], redis_url=REDIS_URL, artifact_dir=stack["artifacts"],
                        api_key_pepper=TEST_PEPPER, env="test")
    with TestClient(create_app(settings)) as client:
        yield client
    mp.undo()
    get_worker_settings.cache_clear()


def new_team(stack, name: str):
    with session_scope(stack["sessions"]) as s:
        team = repo.create_team(s, f"{name}-{uuid.uuid4().hex[:6]}")
        _, key = repo.create_api_key(s, team.id, TEST_PEPPER.encode())
        return team.id, {"Authorization": f"Bearer {key}"}


def submit(api, headers, spec) -> int:
    r = api.post("/v1/studies", json={"spec": spec}, headers=headers)
    assert r.status_code == 201, r.text
    assert r.json()["status"] == "queued"
    return r.json()["id"]


def poll(api, headers, sid, until=lambda b: b["status"] in TERMINAL, timeout=480.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        body = api.get(f"/v1/studies/{sid}", headers=headers).json()
        if until(body):
            return body
        assert time.monotonic() < deadline, f"study {sid} stuck: {body['status']} {body['progress']}"
        time.sleep(0.1)


def optimum(api, headers, sid) -> dict:
    r = api.get(f"/v1/studies/{sid}/optimum", headers=headers)
    assert r.status_code == 200, r.text
    return r.json()


def duplicates(stack, team_id) -> list:
    """Content keys stored more than once for the team (must be none)."""
    with stack["engine"].connect() as c:
        return c.execute(text("SELECT content_key, count(*) FROM evaluations WHERE team_id = :t "
                              "GROUP BY content_key HAVING count(*) > 1"), {"t": team_id}).all()


def study_rows(stack, sid) -> list[Evaluation]:
    from service.orchestration.studies import study_rows as ids_of

    with session_scope(stack["sessions"]) as s:
        st = s.get(Study, sid)
        ids = ids_of(st)
        rows = {r.id: r for r in s.scalars(select(Evaluation).where(Evaluation.id.in_(ids)))}
        return [rows[i] for i in ids]


def assert_same(opt: dict, ref: dict) -> None:
    """Same optimum. The trajectory is deterministic; the values agree to round-off (a batch of LF
    points may be grouped differently in another process, which changes the last bits)."""
    assert opt["x"].keys() == ref["x"].keys()
    for k in ref["x"]:
        assert opt["x"][k] == pytest.approx(ref["x"][k], rel=1e-9, abs=1e-12), f"optimum {k}"
    assert opt["objective"] == pytest.approx(ref["objective"], rel=1e-9), "objective"
    assert (opt["n_hf"], opt["n_lf"], opt["nit"], opt["status"]) == (ref["n_hf"], ref["n_lf"], ref["nit"], ref["status"])
    assert opt["message"] == ref["message"]


def run_embedded(spec, tmp: Path) -> dict:
    """The same study with the in-process executor on its own SQLite database."""
    from service.store.artifacts import ArtifactStore
    from service.orchestration.studies import kick, submit_study
    from workers.executor import InProcessExecutor

    url = f"sqlite:///{tmp / 'embedded.db'}"
    upgrade(url)
    engine = make_engine(url)
    sessions = make_session_factory(engine)
    try:
        with session_scope(sessions) as s:
            team = repo.create_team(s, "embedded")
            sid = submit_study(s, team.id, spec).id
        ex = InProcessExecutor(sessions, ArtifactStore(tmp / "embedded-artifacts").ensure())
        kick(ex, sid)
        ex.run_pending()
        with session_scope(sessions) as s:
            st = repo.get_study(s, sid)
            assert st.status == "done", (st.status, st.error)
            return dict(st.progress["optimum"])
    finally:
        engine.dispose()


# ------------------------------------------------------------------ tests
@pytest.fixture(scope="module")
def reference(stack, api, tmp_path_factory):
    """The tiny MF study run uninterrupted by a Celery worker, and by the embedded executor."""
    team_id, h = new_team(stack, "ref")
    w = Worker(stack)
    try:
        embedded: dict = {}
        t = threading.Thread(target=lambda: embedded.update(run_embedded(TINY, tmp_path_factory.mktemp("emb"))))
        sid = submit(api, h, TINY)
        t.start()
        body = poll(api, h, sid)
        t.join(timeout=480)
    finally:
        w.stop()
    assert body["status"] == "done", body
    return {"team_id": team_id, "headers": h, "study_id": sid, "optimum": optimum(api, h, sid),
            "embedded": embedded, "rows": study_rows(stack, sid)}


def test_celery_study_over_http_equals_the_embedded_run(reference, stack):
    opt = reference["optimum"]
    assert opt["feasible"] and opt["n_hf"] >= 4
    assert reference["embedded"], "the embedded run did not finish"
    assert_same(opt, reference["embedded"])
    rows = reference["rows"]
    assert len(rows) == opt["n_hf"] and all(r.state == "done" and r.attempts == 0 for r in rows)
    assert duplicates(stack, reference["team_id"]) == []


def test_worker_killed_during_an_hf_task(reference, stack, api, workers):
    team_id, h = new_team(stack, "kill-hf")
    first = workers(DFSM_TEST_SLOW_STAGES="hifi=3")
    sid = submit(api, h, TINY)
    # wait until an HF simulation of this team is running (after the training run: mid-study)
    deadline = time.monotonic() + 120
    while True:
        with session_scope(stack["sessions"]) as s:
            running = s.scalars(select(Evaluation).where(Evaluation.team_id == team_id,
                                                         Evaluation.state == "running")).all()
            n_done = s.scalar(select(func.count()).select_from(Evaluation).where(
                Evaluation.team_id == team_id, Evaluation.state == "done"))
        if running and n_done >= 1:
            break
        assert time.monotonic() < deadline, "no HF task started"
        time.sleep(0.05)
    victim = running[0].id
    first.kill()
    with session_scope(stack["sessions"]) as s:
        row = s.get(Evaluation, victim)
        assert row.state == "running" and row.claimed_by.startswith("hifi@"), "killed in the middle of the task"
    workers()  # a new worker: the sweeper puts the lost row back and it runs again
    body = poll(api, h, sid)
    assert body["status"] == "done", body
    assert_same(optimum(api, h, sid), reference["optimum"])
    rows = study_rows(stack, sid)
    assert [r.content_key for r in rows] == [r.content_key for r in reference["rows"]], "no evaluation lost"
    assert all(r.state == "done" for r in rows)
    assert duplicates(stack, team_id) == [], "no evaluation stored twice"
    with session_scope(stack["sessions"]) as s:
        assert s.get(Evaluation, victim).attempts == 1, "the lost attempt is counted"
        assert s.scalar(select(func.count()).select_from(Evaluation).where(Evaluation.team_id == team_id)) == len(rows)


def test_worker_killed_during_a_control_step(reference, stack, api, workers):
    team_id, h = new_team(stack, "kill-control")
    first = workers(DFSM_TEST_SLOW_STAGES="control_step=1.5")
    sid = submit(api, h, TINY)

    deadline = time.monotonic() + 180
    while True:  # a control step holds the study, after the first HF results
        with session_scope(stack["sessions"]) as s:
            st = s.get(Study, sid)
            held = (st.status == "running" and (st.claimed_by or "").startswith("control@")
                    and (st.progress or {}).get("n_hf", 0) >= 1)
            version = st.state_version
        if held:
            break
        assert st.status not in TERMINAL and time.monotonic() < deadline, (st.status, st.progress)
        time.sleep(0.05)
    first.kill()
    with session_scope(stack["sessions"]) as s:
        st = s.get(Study, sid)
        assert st.state_version == version, "the killed step stored nothing"
    workers()
    body = poll(api, h, sid)
    assert body["status"] == "done", body
    assert body["attempts"] == 1, "the lost control step is counted"
    assert_same(optimum(api, h, sid), reference["optimum"])
    rows = study_rows(stack, sid)
    assert [r.content_key for r in rows] == [r.content_key for r in reference["rows"]]
    assert all(r.state == "done" for r in rows) and duplicates(stack, team_id) == []
    its = api.get(f"/v1/studies/{sid}/iterations", headers=h).json()
    assert [i["index"] for i in its["data"]] == list(range(reference["optimum"]["nit"]))


def test_overlapping_study_reuses_the_cached_hf_evaluations(reference, stack, api, workers):
    """A second study of the same team starting at the same x0: that point is not simulated again."""
    h, team_id = reference["headers"], reference["team_id"]
    with session_scope(stack["sessions"]) as s:
        before = s.scalar(select(func.count()).select_from(Evaluation).where(Evaluation.team_id == team_id))
    workers()
    spec = {**copy.deepcopy(TINY), "fidelity": "high", "optimizer": {"single": {"max_evals": 3}}}
    sid = submit(api, h, spec)
    assert poll(api, h, sid)["status"] == "done"
    evs = api.get(f"/v1/studies/{sid}/evaluations", headers=h).json()["data"]
    cached = [e for e in evs if e["cached"]]
    new = [e for e in evs if not e["cached"]]
    ref_keys = {r.content_key for r in reference["rows"]}
    assert len(evs) == 3
    assert len(cached) >= 1 and all(e["content_key"] in ref_keys for e in cached)
    assert evs[0]["cached"] and evs[0]["design_point"] == {"omega_pc": 0.18, "zeta_pc": 2.2}
    with session_scope(stack["sessions"]) as s:
        after = s.scalar(select(func.count()).select_from(Evaluation).where(Evaluation.team_id == team_id))
    assert after - before == len(new), "only the new points were simulated"
    assert duplicates(stack, team_id) == []


def test_a_failing_hf_task_fails_its_row_and_the_study_with_a_reason(stack, api, workers):
    """The task raises (not the simulation): the row is failed with the reason, the chord's error
    callback advances the study, and the study fails with the reason instead of hanging."""
    team_id, h = new_team(stack, "fail")
    workers(DFSM_TEST_FAIL_STAGES="hifi")
    sid = submit(api, h, TINY)
    body = poll(api, h, sid, timeout=60)
    assert body["status"] == "failed", body
    (row,) = study_rows(stack, sid)
    assert row.state == "failed"
    assert row.reason == "HF task failed: DFSM_TEST_FAIL_STAGES: injected failure in stage hifi", "no class names"
    assert body["error"] == (f"dfsm: the high-fidelity training run at {row.design_point} failed: {row.reason}")
