"""Cancellation stops running work, on a real Celery worker with real Redis and PostgreSQL.

A single-fidelity HF study whose first HF simulation takes about a minute on this machine
(a 1800 s load case of the reference backend) is cancelled while that simulation runs: the
task must stop within a few seconds (the cooperative check in the simulation loop, polled every
0.5 s here), the row goes back to ``pending`` (not failed: a later study may want it), the
study's two HF tasks still waiting in the queue are removed from it by the cancel (the worker
never receives them), nothing of the study stays in the queues, the sweeper sends no second copy of a still-queued message,
and the worker is free for the next study at once.

The fixtures (fresh PostgreSQL database, Redis key prefix, worker subprocesses, the API on the
same broker) are the ones of :mod:`tests.integration.test_worker`.
"""
from __future__ import annotations

import copy
import json
import time
from datetime import datetime, timezone

import redis
from sqlalchemy import select

from service.store.models import Evaluation, Study
from service.store.session import session_scope

from .test_studies_api import TINY
from .test_worker import REDIS_URL, api, new_team, poll, redis_prefix, stack, submit, workers  # noqa: F401

#: Three load cases: the solo worker runs one HF task while the other two wait in the hifi queue.
LONG_HF = {**copy.deepcopy(TINY), "name": "long_hf", "fidelity": "high",
           "load_cases": {"mean_winds": [12, 14, 16], "seeds": 1, "duration": 1800, "transient": 30},
           "optimizer": {"single": {"max_evals": 3}}}


def _running_row(stack, team_id, timeout=120.0) -> Evaluation:
    deadline = time.monotonic() + timeout
    while True:
        with session_scope(stack["sessions"]) as s:
            row = s.scalars(select(Evaluation).where(Evaluation.team_id == team_id,
                                                     Evaluation.state == "running")).first()
            if row is not None:
                return row
        assert time.monotonic() < deadline, "no HF task started"
        time.sleep(0.05)


def test_a_cancelled_studys_running_hf_task_stops(stack, api, workers, redis_prefix):  # noqa: F811
    w = workers(DFSM_CANCEL_POLL_S="0.5")
    team_id, h = new_team(stack, "cancel")
    sid = submit(api, h, LONG_HF)
    row = _running_row(stack, team_id)
    time.sleep(2.0)  # well inside the simulation (about a minute long)
    q = redis.Redis.from_url(REDIS_URL)
    hifi = f"{redis_prefix}hifi"
    assert q.llen(hifi) == 2, "the other two HF tasks wait in the queue"
    with session_scope(stack["sessions"]) as s:
        waiting = [e.id for e in s.scalars(select(Evaluation).where(Evaluation.team_id == team_id,
                                                                    Evaluation.state == "pending"))]
        assert len(waiting) == 2 and all(s.get(Evaluation, e).queued_at is not None for e in waiting)
    r = api.post(f"/v1/studies/{sid}/cancel", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
    t_cancel = time.monotonic()
    # the queued tasks are taken out of the queue by the cancel itself (not skipped when a worker
    # gets to them): gone while the running one still runs, never received by the worker
    assert q.llen(hifi) == 0, "the cancel left the study's queued HF tasks in the queue"
    with session_scope(stack["sessions"]) as s:
        assert [s.get(Evaluation, e).queued_at for e in waiting] == [None, None], \
            "purged rows no longer count as queued (the team's queued-HF limit)"
    deadline = t_cancel + 10.0
    while True:
        with session_scope(stack["sessions"]) as s:
            state = s.get(Evaluation, row.id).state
        if state != "running":
            break
        assert time.monotonic() < deadline, "the HF task still runs 10 s after the cancel"
        time.sleep(0.1)
    stopped_after = time.monotonic() - t_cancel
    assert stopped_after < 5.0, f"the HF task stopped only {stopped_after:.1f} s after the cancel"
    with session_scope(stack["sessions"]) as s:
        ev = s.get(Evaluation, row.id)
        assert (ev.state, ev.claimed_by, ev.reason, ev.metrics) == ("pending", None, None, None), \
            "a cancelled row is pending again, not failed"
        st = s.get(Study, sid)
        assert st.status == "cancelled" and st.error is None
    deadline = time.monotonic() + 10.0
    while "cancelled (no unfinished study wants it)" not in w.log.read_text():
        assert time.monotonic() < deadline, w.log.read_text()[-3000:]
        time.sleep(0.1)

    # nothing of it stays queued, and the sweeper (every second here) sends no copies
    time.sleep(3.0)
    for name in ("control", "lofi", "hifi"):
        assert q.llen(f"{redis_prefix}{name}") == 0, f"messages left in the {name} queue"
    received = [line for line in w.log.read_text().splitlines() if "dfsm.hifi[" in line and "received" in line]
    assert len(received) == 1, received  # the running one only: the two purged never reached the worker

    # the worker is free at once: a short study of another team runs to the end
    other_id, h2 = new_team(stack, "after-cancel")
    quick = {**copy.deepcopy(TINY), "fidelity": "high", "optimizer": {"single": {"max_evals": 1}}}
    sid2 = submit(api, h2, quick)
    body = poll(api, h2, sid2, timeout=120)
    assert body["status"] == "done", body


def test_the_sweeper_sends_no_second_copy_of_a_queued_message(stack, api, redis_prefix):  # noqa: F811
    """With no worker consuming, the sweeper's kicks of a queued study leave one message, not one
    per sweep (the issue saw 53 copies)."""
    from workers.celery_app import make_celery
    from service.store.worker_settings import get_worker_settings
    from workers.dispatch import CeleryDispatcher
    from service.orchestration.context import Context
    from service.orchestration.sweeper import sweep

    import os
    os.environ["DFSM_REDIS_KEY_PREFIX"] = redis_prefix
    get_worker_settings.cache_clear()
    try:
        cfg = get_worker_settings().model_copy(update={"kick_after_s": 0.01, "sweep_interval_s": 1.0})
        ctx = Context(sessions=stack["sessions"], dispatcher=CeleryDispatcher(make_celery(REDIS_URL)), config=cfg)
        team_id, h = new_team(stack, "sweep-dup")
        r = redis.Redis.from_url(REDIS_URL)
        before = r.llen(f"{redis_prefix}control")
        with session_scope(stack["sessions"]) as s:
            from service.store import repository as repo

            st = repo.create_study(s, team_id, "waiting", "controller", "high", copy.deepcopy(TINY))
            sid = st.id
        time.sleep(0.05)
        kicked = [sid in sweep(ctx)["kicked"] for _ in range(5)]
        assert all(kicked), "the study is idle and queued: every sweep wants to kick it"
        assert r.llen(f"{redis_prefix}control") - before == 1, "one message, not one per sweep"
        with session_scope(stack["sessions"]) as s:
            s.get(Study, sid).status = "cancelled"
    finally:
        os.environ.pop("DFSM_REDIS_KEY_PREFIX", None)
        get_worker_settings.cache_clear()


def test_cancel_purges_only_the_studys_messages(stack, api, redis_prefix):  # noqa: F811
    """With no worker consuming: the cancel removes the study's control, lofi and HF messages
    from Redis, and leaves another study's, and an HF task whose row another study waits on."""
    from celery import Celery

    from service.store import repository as repo
    from workers.dispatch import CeleryDispatcher, _task_and_args

    team_id, h = new_team(stack, "purge")
    with session_scope(stack["sessions"]) as s:
        a = repo.create_study(s, team_id, "a", "controller", "high", copy.deepcopy(TINY)).id
        b = repo.create_study(s, team_id, "b", "controller", "high", copy.deepcopy(TINY)).id
        rows = []
        for i in range(2):
            ev, _ = repo.get_or_create_evaluation(s, team_id=team_id, content_key=f"{i}" * 64, fidelity="high",
                                                  design_point={"omega_pc": 0.18}, load_case={"mean_wind": 14.0 + i},
                                                  backend="reference", backend_version="1", study_id=a)
            ev.queued_at = datetime.now(timezone.utc)
            rows.append(ev.id)
        st_b = s.get(Study, b)
        st_b.status, st_b.progress = "awaiting_hf", {"hf_rows": [rows[0]]}  # b waits on the first row
    d = api.app.state.dispatcher
    assert isinstance(d, CeleryDispatcher) and isinstance(d.app, Celery)
    q = redis.Redis.from_url(REDIS_URL)
    d.advance(a)
    d.lofi(a, 3)
    d.hifi(rows[0], a)
    d.hifi(rows[1], a)
    d.hifi_fanout(a, rows)  # a chord's header tasks
    d.advance(b)
    r = api.post(f"/v1/studies/{a}/cancel", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text

    def left(name):
        return sorted(_task_and_args(json.loads(m)) for m in q.lrange(f"{redis_prefix}{name}", 0, -1))

    assert ("dfsm.advance", (b, False)) in left("control") and not any(args[0] == a for _, args in left("control"))
    assert not any(args[0] == a for _, args in left("lofi"))
    assert left("hifi") == sorted([("dfsm.hifi", (rows[0], a, False)), ("dfsm.hifi", (rows[0], a, True))]), \
        "only the HF tasks of the row study b waits on stay"
    with session_scope(stack["sessions"]) as s:
        assert s.get(Evaluation, rows[0]).queued_at is not None and s.get(Evaluation, rows[1]).queued_at is None
        s.get(Study, b).status = "cancelled"
    for name in ("control", "hifi"):
        q.delete(f"{redis_prefix}{name}")
