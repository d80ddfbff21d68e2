"""The storage contract (service.store.repository), run against SQLite AND PostgreSQL.

Concurrency is real: the race tests use separate sessions (separate connections) in
separate threads, released together by a barrier.
"""
from __future__ import annotations

import logging
import math
import threading
from datetime import timedelta
from typing import Callable

import pytest
from sqlalchemy import func, select, text, update

from service.store import repository as repo
from service.store.models import ApiKey, Evaluation, Iteration, Study
from service.store.session import session_scope

PEPPER = b"contract-pepper"


def _team(sessions, name: str) -> int:
    with session_scope(sessions) as s:
        return repo.create_team(s, name).id


def _study(sessions, team_id: int, name: str = "s") -> int:
    with session_scope(sessions) as s:
        return repo.create_study(s, team_id, name, "controller", "multi", {"x0": [1.0]}).id


def _evaluation(sessions, team_id: int, key: str, study_id=None, fidelity="high") -> int:
    with session_scope(sessions) as s:
        ev, created = repo.get_or_create_evaluation(
            s, team_id=team_id, content_key=key, fidelity=fidelity, design_point={"omega_pc": 0.2},
            load_case={"wind": 12.0, "seed": 1}, backend="reference", backend_version="1", study_id=study_id)
        assert created
        return ev.id


def _race(n: int, fn: Callable[[int], object]) -> list:
    """Run ``fn(i)`` in ``n`` threads released together; return the results (re-raise errors)."""
    barrier = threading.Barrier(n)
    results: list = [None] * n
    errors: list = []

    def run(i: int) -> None:
        try:
            barrier.wait(timeout=10)
            results[i] = fn(i)
        except BaseException as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in threads), "a racing thread hung (lock never released?)"
    if errors:
        raise errors[0]
    return results


# ------------------------------------------------------------------ values and clock
def test_nonfinite_floats_round_trip_identically(sessions):
    team = _team(sessions, "t")
    study = _study(sessions, team)
    values = [math.nan, math.inf, -math.inf, 0.5, None]
    with session_scope(sessions) as s:
        for i, v in enumerate(values):
            repo.append_iteration(s, study, i, center=[v, 1.0], radius=1.0, ratio=v, merit=v,
                                  payload={"nested": {"v": v, "list": [v]}})
        repo.save_optimizer_state(s, study, 0, {"f": [math.nan, math.inf], "ok": 1.0, "t": (1, 2)})
    with session_scope(sessions) as s:
        rows, count = repo.list_iterations(s, study)
        assert count == len(values)
        for row, v in zip(rows, values):
            for got in (row.ratio, row.merit, row.center[0], row.payload["nested"]["v"], row.payload["nested"]["list"][0]):
                if v is None:
                    assert got is None
                elif math.isnan(v):
                    assert isinstance(got, float) and math.isnan(got), f"NaN came back as {got!r}"
                else:
                    assert got == v
        st = repo.get_study(s, study)
        assert math.isnan(st.optimizer_state["f"][0]) and st.optimizer_state["f"][1] == math.inf
        assert st.optimizer_state["t"] == [1, 2]
        # NaN sorts after every number on both databases
        order = s.scalars(select(Iteration.index).where(Iteration.study_id == study, Iteration.ratio.is_not(None))
                          .order_by(Iteration.ratio)).all()
        assert order == [2, 3, 1, 0]


def test_timestamps_come_from_the_database_clock_in_utc(sessions):
    team = _team(sessions, "t")
    ev = _evaluation(sessions, team, "a" * 64)
    with session_scope(sessions) as s:
        now = repo.db_now(s)
        row = repo.claim_evaluation(s, ev, "w1")
    assert now.tzinfo is not None and now.utcoffset() == timedelta(0)
    for ts in (row.created_at, row.heartbeat_at, row.started_at, row.updated_at):
        assert ts.tzinfo is not None and ts.utcoffset() == timedelta(0)
    assert abs(row.heartbeat_at - now) < timedelta(seconds=5)
    assert row.created_at <= row.heartbeat_at + timedelta(seconds=1)


# ------------------------------------------------------------------ claims
def test_two_sessions_claim_the_same_evaluation_once(sessions):
    team = _team(sessions, "t")
    for trial in range(4):
        ev = _evaluation(sessions, team, f"{trial:064d}")

        def claim(i: int, ev=ev):
            with session_scope(sessions) as s:
                row = repo.claim_evaluation(s, ev, f"worker-{i}")
                return None if row is None else row.claimed_by

        winners = [w for w in _race(2, claim) if w is not None]
        assert len(winners) == 1, f"trial {trial}: claims won by {winners}"
        with session_scope(sessions) as s:
            row = repo.get_evaluation(s, ev)
            assert (row.state, row.claimed_by) == ("running", winners[0])


def test_a_claimed_evaluation_is_not_claimable_from_another_session(sessions):
    team = _team(sessions, "t")
    ev = _evaluation(sessions, team, "b" * 64)
    a, b = sessions(), sessions()
    try:
        assert repo.claim_evaluation(a, ev, "A").claimed_by == "A"
        a.commit()
        assert repo.claim_evaluation(b, ev, "B") is None
        b.commit()
        assert repo.get_evaluation(b, ev).claimed_by == "A"
        with pytest.raises(repo.NotFound) as info:
            repo.claim_evaluation(b, 999_999, "B")
        assert info.value.detail == "Evaluation not found"
    finally:
        a.close()
        b.close()


def test_concurrent_workers_claim_disjoint_evaluations(sessions):
    team = _team(sessions, "t")
    ids = {_evaluation(sessions, team, f"{i:064x}") for i in range(12)}
    _evaluation(sessions, team, "f" * 64, fidelity="low")  # filtered out by fidelity

    def work(i: int) -> list[int]:
        got = []
        while True:
            with session_scope(sessions) as s:
                row = repo.claim_next_evaluation(s, f"w{i}", fidelity="high")
                if row is None:
                    return got
                got.append(row.id)

    claimed = _race(3, work)
    flat = [i for part in claimed for i in part]
    assert sorted(flat) == sorted(ids), "every evaluation claimed exactly once"


# ------------------------------------------------------------------ idempotent writes
def test_content_key_is_an_idempotency_key_shared_by_the_team(sessions):
    a, b = _team(sessions, "a"), _team(sessions, "b")
    study1, study2 = _study(sessions, a, "first"), _study(sessions, a, "second")
    kw = dict(fidelity="high", design_point={"x": 1}, load_case={"w": 12}, backend="openfast", backend_version="5.0")
    with session_scope(sessions) as s:
        ev1, c1 = repo.get_or_create_evaluation(s, team_id=a, content_key="k" * 64, study_id=study1, **kw)
        ev2, c2 = repo.get_or_create_evaluation(s, team_id=a, content_key="k" * 64, study_id=study2, **kw)
        ev3, c3 = repo.get_or_create_evaluation(s, team_id=b, content_key="k" * 64, **kw)
    assert (c1, c2, c3) == (True, False, True)
    assert ev1.id == ev2.id and ev2.study_id == study1, "the second study reuses the first study's row"
    assert ev3.id != ev1.id, "teams do not share evaluations"

    def create(i: int):
        with session_scope(sessions) as s:
            ev, created = repo.get_or_create_evaluation(s, team_id=a, content_key="r" * 64, **kw)
            return ev.id, created

    results = _race(2, create)
    assert len({r[0] for r in results}) == 1 and sorted(r[1] for r in results) == [False, True]
    with session_scope(sessions) as s:
        assert s.scalar(select(func.count()).select_from(Evaluation).where(Evaluation.content_key == "r" * 64)) == 1


def test_second_tell_of_a_finished_result_is_a_logged_no_op(sessions, caplog):
    team = _team(sessions, "t")
    ev = _evaluation(sessions, team, "c" * 64)
    with session_scope(sessions) as s:
        repo.claim_evaluation(s, ev, "w1")
    with session_scope(sessions) as s:
        assert repo.put_evaluation_result(s, ev, "done", metrics={"del_twr": 1.5, "std": math.nan},
                                          artifacts={"outb": "hf/x.outb"}) is True
    with caplog.at_level(logging.INFO, logger="service.store.repository"), session_scope(sessions) as s:
        assert repo.put_evaluation_result(s, ev, "done", metrics={"del_twr": 99.0}) is False
        assert repo.put_evaluation_result(s, ev, "failed", reason="late failure") is False
    assert "already done; second result ignored" in caplog.text
    with session_scope(sessions) as s:
        row = repo.get_evaluation(s, ev)
        assert row.state == "done" and row.metrics["del_twr"] == 1.5 and math.isnan(row.metrics["std"])
        assert row.artifacts == {"outb": "hf/x.outb"} and row.finished_at is not None and row.claimed_by is None
        with pytest.raises(ValueError, match="needs a reason"):
            repo.put_evaluation_result(s, ev, "failed")
        with pytest.raises(repo.NotFound):
            repo.put_evaluation_result(s, 123_456, "done", metrics={})


def test_iteration_append_is_idempotent(sessions):
    team = _team(sessions, "t")
    study = _study(sessions, team)
    with session_scope(sessions) as s:
        first, created = repo.append_iteration(s, study, 0, center=[0.1], radius=0.5, ratio=0.9, accepted=True, merit=2.0)
    assert created
    with session_scope(sessions) as s:
        again, created = repo.append_iteration(s, study, 0, center=[9.9], radius=9.0)
    assert not created and again.id == first.id and again.radius == 0.5 and again.center == [0.1]

    def append(i: int):
        with session_scope(sessions) as s:
            return repo.append_iteration(s, study, 1, center=[float(i)], radius=1.0)[1]

    assert sorted(_race(2, append)) == [False, True]
    with session_scope(sessions) as s:
        rows, count = repo.list_iterations(s, study)
        assert count == 2 and [r.index for r in rows] == [0, 1]
        assert [r.index for r in repo.list_iterations(s, study, after=0)[0]] == [1]


# ------------------------------------------------------------------ optimistic locking
def test_optimizer_state_save_detects_a_concurrent_save(sessions):
    team = _team(sessions, "t")
    study = _study(sessions, team)
    a, b = sessions(), sessions()
    try:
        va, vb = repo.get_study(a, study).state_version, repo.get_study(b, study).state_version
        assert va == vb == 0
        assert repo.save_optimizer_state(a, study, va, {"k": "from A"}, progress={"iter": 1}) == 1
        a.commit()
        with pytest.raises(repo.StaleVersion) as info:
            repo.save_optimizer_state(b, study, vb, {"k": "from B"})
        b.rollback()
        assert (info.value.expected, info.value.current) == (0, 1)
        assert "reload the state" in str(info.value)
        st = repo.get_study(b, study)
        assert st.optimizer_state == {"k": "from A"} and st.progress == {"iter": 1} and st.state_version == 1
    finally:
        a.close()
        b.close()

    def save(i: int):
        with session_scope(sessions) as s:
            try:
                return repo.save_optimizer_state(s, study, 1, {"k": i})
            except repo.StaleVersion:
                return "stale"

    results = _race(2, save)
    assert sorted(map(str, results)) == ["2", "stale"]
    with session_scope(sessions) as s:
        with pytest.raises(repo.NotFound):
            repo.save_optimizer_state(s, 424_242, 0, {})


# ------------------------------------------------------------------ sweeper
def _age_heartbeat(sessions, model, id_: int, seconds: float) -> None:
    with session_scope(sessions) as s:
        now = repo.db_now(s)
        s.execute(update(model).where(model.id == id_).values(heartbeat_at=now - timedelta(seconds=seconds)))


def test_sweeper_requeues_stale_work_then_fails_it_past_the_cap(sessions):
    team = _team(sessions, "t")
    stale, fresh = _evaluation(sessions, team, "d" * 64), _evaluation(sessions, team, "e" * 64)
    for attempt in range(1, 4):
        with session_scope(sessions) as s:
            assert repo.claim_evaluation(s, stale, "dead-worker") is not None
            if attempt == 1:
                assert repo.claim_evaluation(s, fresh, "live-worker") is not None
        _age_heartbeat(sessions, Evaluation, stale, 3600)
        with session_scope(sessions) as s:
            result = repo.sweep_stale_evaluations(s, stale_after_s=60, max_attempts=2)
        with session_scope(sessions) as s:
            row = repo.get_evaluation(s, stale)
            if attempt <= 2:
                assert result.requeued == [stale] and result.failed == []
                assert (row.state, row.attempts, row.claimed_by) == ("pending", attempt, None)
                assert repo.heartbeat_evaluation(s, stale, "dead-worker") is False, "the claim is gone"
            else:
                assert result.requeued == [] and result.failed == [stale]
                assert (row.state, row.attempts) == ("failed", 3)
                assert "no heartbeat for more than 60 s" in row.reason and "cap reached" in row.reason
            live = repo.get_evaluation(s, fresh)
            assert (live.state, live.attempts) == ("running", 0), "fresh heartbeats are left alone"
            assert repo.heartbeat_evaluation(s, fresh, "live-worker") is True
        if attempt == 3:
            break
    with session_scope(sessions) as s:
        assert repo.retry_evaluation(s, stale) is True
        row = repo.get_evaluation(s, stale)
        assert (row.state, row.attempts, row.reason) == ("pending", 0, None)


def test_sweeper_requeues_stale_studies(sessions):
    team = _team(sessions, "t")
    study = _study(sessions, team)
    with session_scope(sessions) as s:
        assert repo.claim_study(s, study, "controller-1").status == "running"
        assert repo.claim_study(s, study, "controller-2") is None
    _age_heartbeat(sessions, Study, study, 600)
    with session_scope(sessions) as s:
        assert repo.sweep_stale_studies(s, stale_after_s=120, max_attempts=0).failed == [study]
        st = repo.get_study(s, study)
        assert st.status == "failed" and "cap reached" in st.error and st.finished_at is not None


# ------------------------------------------------------------------ study status
def test_finished_or_cancelled_studies_are_not_revived(sessions):
    team = _team(sessions, "t")
    study = _study(sessions, team)
    with session_scope(sessions) as s:
        assert repo.request_cancel(s, team, study).status == "cancelled"
        assert repo.set_study_status(s, study, "running") is False
        assert repo.claim_study(s, study, "w") is None
        assert repo.get_study(s, study).status == "cancelled"
        with pytest.raises(ValueError, match="study status must be one of"):
            repo.set_study_status(s, study, "paused")


# ------------------------------------------------------------------ team isolation
def test_another_teams_ids_are_not_found(sessions):
    a, b = _team(sessions, "alpha"), _team(sessions, "beta")
    study = _study(sessions, a)
    ev = _evaluation(sessions, a, "9" * 64, study_id=study)
    with session_scope(sessions) as s:
        ds = repo.create_dataset(s, a, "runs", "csv", [repo.NewDatasetFile(
            filename="r.csv", format="csv", artifact_path="datasets/ab/x.csv", sha256="0" * 64, size_bytes=10,
            channels={"wind": "Wind1VelX"}, n_samples=10, dt=0.1, duration=0.9, mean_wind=11.0)])
        hf = repo.create_hf_request(s, study, [ev])
        model = repo.create_model(s, a, "m", {"bins": [12]}, dataset_id=ds.id)
    with session_scope(sessions) as s:
        for call, detail in [
            (lambda: repo.get_dataset(s, b, ds.id), "Dataset not found"),
            (lambda: repo.get_dataset(s, b, 987_654), "Dataset not found"),
            (lambda: repo.get_study(s, study, team_id=b), "Study not found"),
            (lambda: repo.get_evaluation(s, ev, team_id=b), "Evaluation not found"),
            (lambda: repo.get_hf_request(s, hf.id, team_id=b), "HF request not found"),
            (lambda: repo.get_model(s, model.id, team_id=b), "Model not found"),
            (lambda: repo.list_iterations(s, study, team_id=b), "Study not found"),
            (lambda: repo.list_pareto_points(s, study, team_id=b), "Study not found"),
            (lambda: repo.request_cancel(s, b, study), "Study not found"),
            (lambda: repo.create_model(s, b, "m", {}, dataset_id=ds.id), "Dataset not found"),
            (lambda: repo.get_or_create_evaluation(s, team_id=b, content_key="z" * 64, fidelity="low",
                                                   design_point={}, load_case={}, backend="dfsm",
                                                   backend_version="1", study_id=study), "Study not found"),
        ]:
            with pytest.raises(repo.NotFound) as info:
                call()
            assert info.value.detail == detail
        assert repo.list_datasets(s, b) == ([], 0)
        assert repo.list_studies(s, b) == ([], 0)
        assert repo.list_evaluations(s, b) == ([], 0)
        assert repo.find_evaluation(s, b, "9" * 64) is None
        assert repo.get_dataset(s, a, ds.id).files[0].mean_wind == 11.0
        assert [e.id for e in repo.list_evaluations(s, a, study_id=study)[0]] == [ev]


def test_api_keys_are_stored_as_peppered_hashes(sessions):
    team = _team(sessions, "keys")
    with session_scope(sessions) as s:
        row, key = repo.create_api_key(s, team, PEPPER, label="ci")
        assert repo.authenticate_key(s, key, PEPPER).id == team
        for bad_key, pepper in [(key, b"other-pepper"), (key + "x", PEPPER), ("not-a-key", PEPPER), ("", PEPPER)]:
            with pytest.raises(repo.InvalidKey):
                repo.authenticate_key(s, bad_key, pepper)
        stored = s.execute(select(ApiKey.key_hash, ApiKey.prefix, ApiKey.label)).all()
        assert len(stored) == 1 and key not in stored[0] and key.startswith(stored[0].prefix)
        assert len(stored[0].key_hash) == 64
        repo.revoke_api_key(s, team, row.id)
        with pytest.raises(repo.InvalidKey):
            repo.authenticate_key(s, key, PEPPER)
        with pytest.raises(repo.Conflict):
            repo.create_team(s, "keys")


def test_deleting_a_study_keeps_its_evaluations(sessions):
    team = _team(sessions, "t")
    study = _study(sessions, team)
    ev = _evaluation(sessions, team, "7" * 64, study_id=study)
    with session_scope(sessions) as s:
        repo.append_iteration(s, study, 0, center=[0.0], radius=1.0)
        repo.replace_pareto_points(s, study, [{"label": "A", "x": [1.0], "objectives": [1.0, math.inf]}])
        repo.replace_pareto_points(s, study, [{"label": "B", "x": [2.0], "objectives": [2.0, 1.0]},
                                              {"label": "C", "x": [3.0], "objectives": [3.0, 0.5]}])
        assert [p.label for p in repo.list_pareto_points(s, study)] == ["B", "C"]
    with session_scope(sessions) as s:
        s.delete(repo.get_study(s, study))
    with session_scope(sessions) as s:
        row = repo.get_evaluation(s, ev)
        assert row.study_id is None, "the cache outlives the study (ON DELETE SET NULL)"
        assert s.scalar(text("SELECT count(*) FROM iterations")) == 0
        assert s.scalar(text("SELECT count(*) FROM pareto_points")) == 0
