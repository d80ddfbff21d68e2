"""The control loop of a study: one control step (:func:`advance`).

The loop's work is split by what runs it: the control step here (claim, feed the reply, ask,
persist: :mod:`.persist`, publish HF requests: :mod:`.hf_publish`), the ``lofi`` work
(:mod:`.lofi`: subproblems, LF batches, the DFSM fit; a whole ``ccd`` study: :mod:`.ccd`),
the ``hifi`` work (:mod:`.hifi`: one point at one load case) and the sweeper
(:mod:`.sweeper`); what they share (the process's :class:`~.context.Context`, claims,
heartbeats, envelopes) is :mod:`.context`. Every function takes ids, re-reads the database,
is idempotent, and sends follow-up work only after its transaction committed (through the
:class:`~service.orchestration.dispatch.Dispatcher` of the context: Celery, or the
in-process executor). The Celery tasks (:mod:`workers.tasks`) and the embedded executor
(:mod:`workers.executor`) are thin shells around them.

Study statuses
--------------
``queued``       a control step is due (submitted, resumed, LF reply stored, swept back)
``running``      held by one worker: a control step (``claimed_by = control@<worker>``) or
                 the LF work of the pending request (``lofi:<seq>`` reserved by the control
                 step, ``lofi:<seq>@<worker>`` once taken), with a heartbeat
``awaiting_hf``  waiting for the HF evaluation rows of the pending request (run by
                 ``hifi`` tasks, or, for the ``external`` backend, answered by the upload of
                 an HF request: see *HF requests*)
``done`` / ``failed`` / ``cancelled``

One control step (:func:`advance`)
----------------------------------
1. claim: ``queued``/``awaiting_hf`` -> ``running`` (one conditional UPDATE; a second
   delivery of the same message finds the study held and returns);
2. rebuild the driver from ``studies.optimizer_state`` (the *envelope*: phase, driver state,
   pending request, LF reply) and the plan from the spec (:mod:`service.orchestration.plans`);
3. feed the reply of the pending request: the LF reply stored by the ``lofi`` task, or the
   HF rows (``evaluations`` by content key; a point's rows aggregated over its load cases);
4. ``ask`` the next request; HF rows are created with get-or-create by content key, so a
   point any study of the team already paid for is a cache hit and the step goes on at once;
5. persist the envelope (optimistic lock on ``state_version``), the new iteration rows
   (``UNIQUE(study_id, index)``) and the progress, then leave the claim conditionally
   (``WHERE claimed_by = me``; a cancel that arrived meanwhile wins);
6. after the commit send what the request needs: ``lofi`` (claim handed to ``lofi:<seq>``),
   or the HF fan-out (a chord of ``hifi`` tasks whose callback is ``advance``), or nothing
   (done: the optimum is in ``progress.optimum``).

Phases of the envelope: ``dfsm`` (fidelity ``low``/``multi`` without a model file: the
training runs are HF rows at the build point, then a ``lofi`` fit task stores the model
artifact and a ``dfsm_models`` row), ``optimize`` (the driver), ``done``.

HF requests (``external`` backend)
----------------------------------
A plan whose HF rows are answered by uploads (``plan.hf_deferred``) sends no ``hifi`` task:
the control step that waits on rows publishes, in its own transaction, one HF request per
design point for the rows no open request of the team covers yet (an ``hf_requests`` row,
its bundle ``.zip`` stored as an artifact, its manifest), lists their ids in
``progress.hf_requests`` and leaves the study ``awaiting_hf``. A repeated step (sweeper,
resume) finds the rows covered and publishes nothing. The upload route
(:mod:`service.hf_requests`) validates the files, writes the rows and advances the studies
whose rows are then all finished (:func:`studies_ready`); the step that consumes them marks
the study's answered requests ``done``.

Crash recovery
--------------
A killed worker loses at most the step it ran: nothing of a step is stored until its commit.
Running work has a heartbeat; the sweeper (:func:`sweep`, in every control worker) puts
evaluations and studies whose heartbeat is older than ``DFSM_STALE_AFTER_S`` back (attempts
+ 1, failed with a reason beyond ``DFSM_MAX_ATTEMPTS``) and sends them again; it also
advances studies that sat idle (a lost message or callback).
"""
from __future__ import annotations

import copy
import logging
import math
from typing import Any, Iterable, Mapping, Optional

from sqlalchemy import update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from service.store import repository as repo
from service.store.models import EvalFidelity, Evaluation
from service.store.session import session_scope
from service.store.types import utcnow

from .dispatch import RecordingDispatcher
from .drivers import Driver, driver_from_state
from .plans import CaseOutcome, Plan
from .ccd import _step_ccd
from .context import (
    AWAITING, DONE, FAILED, QUEUED, RUNNING, TERMINAL, _EV_DONE, _EV_FAILED, _EV_PENDING, _Heartbeat,
    _LOFI_KINDS, _MAX_LOOPS, _Snapshot, _envelope, _fail_study, _fault, _heartbeat_claim, _model_path,
    _release, _rows_by_id, _same_point, _start_held, _team_has_room, public_reason,
)
from .hf_publish import _close_hf_requests, _hf_room, _publish_hf_requests, open_hf_requests
from .persist import _handoff_lofi, _persist
from .study_specs import training
from .drivers import SingleFidelityDriver

__all__ = ["advance"]

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- advance
def advance(ctx: Context, study_id: int, redispatch: bool = False) -> str:
    """One control step of a study (see the module docstring); returns what happened."""
    token = f"control@{ctx.worker}"
    with session_scope(ctx.sessions) as s:
        try:
            st = repo.get_study(s, study_id)
        except repo.NotFound:
            logger.warning("advance: study %s does not exist", study_id)
            return "missing"
        if st.status in TERMINAL:
            return st.status
        if st.status == RUNNING:
            return "busy"  # a control step or LF work holds it; the sweeper frees a lost claim
        if st.started_at is None and not _team_has_room(s, st.team_id, study_id, ctx.config.team_max_running):
            return "held: the team's limit of running studies is reached"  # started when one finishes
        st = repo.claim_study(s, study_id, token, from_statuses=(QUEUED, AWAITING))
        if st is None:
            return "busy"
        snap = _Snapshot(dict(st.spec), copy.deepcopy(st.optimizer_state), st.state_version, st.team_id, st.name,
                         dict(st.progress or {}))
    out = RecordingDispatcher()
    try:
        with _Heartbeat(ctx, _heartbeat_claim(study_id, token), f"study {study_id} control step"):
            _fault("control_step", study_id=study_id)
            outcome = _step(ctx, study_id, token, snap, redispatch, out)
    except repo.StaleVersion as exc:
        logger.warning("advance: %s", exc)
        return "stale"
    except SQLAlchemyError:
        raise  # the database: retried (the claim goes stale, the sweeper re-queues the study)
    except Exception as exc:  # noqa: BLE001 - a study that cannot step fails with the reason
        logger.exception("study %s: control step failed", study_id)
        _fail_study(ctx, study_id, token, f"control step failed: {public_reason(exc)}")
        _start_held(ctx, snap.team_id)
        return "failed"
    out.replay(ctx.dispatcher)
    if outcome in TERMINAL or outcome == "claim lost":
        _start_held(ctx, snap.team_id)
    recheck = getattr(out, "recheck", None)
    if recheck is not None:
        with session_scope(ctx.sessions) as s:
            rows = _rows_by_id(s, recheck[1])
            if rows and all(r.state in (_EV_DONE, _EV_FAILED) for r in rows.values()):
                ctx.dispatcher.advance(study_id)
    return outcome


def _outcome(row: Evaluation) -> CaseOutcome:
    if row.state == _EV_DONE:
        return CaseOutcome(metrics={k: float(v) if v is not None else math.nan for k, v in (row.metrics or {}).items()})
    return CaseOutcome.fail(row.reason or "evaluation failed")


def _create_rows(s: Session, plan: Plan, team_id: int, study_id: int, point: Mapping[str, float],
                 load_cases: Any = None) -> list[int]:
    ids = []
    for r in plan.hf_rows(point, load_cases):
        row, _ = repo.get_or_create_evaluation(
            s, team_id=team_id, content_key=r.content_key, fidelity=EvalFidelity.HIGH.value,
            design_point=r.design_point, load_case=r.load_case, backend=r.backend,
            backend_version=r.backend_version, study_id=study_id)
        if row.state == _EV_FAILED and (row.reason or "").startswith("worker lost"):
            repo.retry_evaluation(s, row.id)  # lost work is worth another try by a new study
        ids.append(row.id)
    return ids


def _step(ctx: Context, study_id: int, token: str, snap: _Snapshot, redispatch: bool,
          out: RecordingDispatcher) -> str:
    env = _envelope(snap.state)
    spec = snap.spec
    if spec.get("kind") == "ccd":
        return _step_ccd(ctx, study_id, token, snap, env, out)
    plan = ctx.plans.get(spec, _model_path(ctx, env))
    driver: Optional[Driver] = driver_from_state(env["driver"]) if env.get("driver") else None
    new_rows: list[int] = []
    changed = False

    def next_seq() -> int:
        env["seq"] = int(env.get("seq", 0)) + 1
        return env["seq"]

    with session_scope(ctx.sessions) as s:
        for _ in range(_MAX_LOOPS):
            pend = env.get("pending")
            if pend is not None:
                kind = pend["kind"]
                if kind in _LOFI_KINDS:
                    reply = env.get("lf_reply")
                    if not reply or reply.get("seq") != pend["seq"]:
                        return _handoff_lofi(ctx, s, study_id, token, snap, env, changed, driver, plan, out)
                    if kind == "fit":
                        env["dfsm"] = {**(env.get("dfsm") or {}), **reply["model"]}
                        env["phase"] = "optimize"
                        plan = ctx.plans.get(spec, _model_path(ctx, env))
                    else:
                        assert driver is not None
                        driver.tell(reply["reply"], pend["request_id"])
                else:  # "hf" or "dfsm_rows": evaluation rows
                    flat = [i for group in pend["rows"] for i in group]
                    rows = _rows_by_id(s, flat)
                    missing = [i for i in flat if i not in rows]
                    if missing:
                        raise RuntimeError(f"evaluation rows {missing} of the pending request disappeared")
                    if not all(rows[i].state in (_EV_DONE, _EV_FAILED) for i in flat):
                        return _wait_hf(ctx, s, study_id, token, snap, env, changed, driver, plan, rows, flat,
                                        new_rows, redispatch, out)
                    if plan.hf_deferred:
                        _close_hf_requests(s, study_id, flat)
                    if kind == "dfsm_rows":
                        # the build point's runs must all succeed; a design point with a failed
                        # run is dropped from the training set (its reason kept)
                        bad = [rows[i] for i in pend["rows"][0] if rows[i].state == _EV_FAILED]
                        if bad:
                            reason = (f"dfsm: the high-fidelity training run at {bad[0].design_point} "
                                      f"failed: {bad[0].reason}")
                            return _finish_failed(ctx, s, study_id, token, snap, env, reason)
                        keep = [g for g in pend["rows"] if all(rows[i].state == _EV_DONE for i in g)]
                        dropped = [{"point": p, "reason": next(rows[i].reason for i in g if rows[i].state != _EV_DONE)}
                                   for p, g in zip(pend["points"], pend["rows"]) if g not in keep]
                        env["dfsm"] = {**(env.get("dfsm") or {}), "rows": [i for g in keep for i in g],
                                       "groups": keep, "dropped": dropped,
                                       "points": [p for p, g in zip(pend["points"], pend["rows"]) if g in keep]}
                        env["pending"] = {"seq": next_seq(), "kind": "fit"}
                        env["lf_reply"] = None
                        changed = True
                        continue
                    assert driver is not None
                    results = [plan.aggregate(p, [_outcome(rows[i]) for i in group])
                               for p, group in zip(pend["points"], pend["rows"])]
                    _note_baseline(env, plan, pend["points"], results, "high")
                    driver.tell(results, pend["request_id"])
                env["pending"] = None
                env["lf_reply"] = None
                changed = True
            # nothing pending: what next?
            if env["phase"] == "dfsm":
                tr = training(spec)
                if tr is None:
                    env["phase"] = "optimize"
                    changed = True
                else:
                    groups = []
                    for p in tr.points or (tr.point,):
                        ids = _create_rows(s, plan, snap.team_id, study_id, p, tr.load_cases)
                        new_rows.extend(ids)
                        env.setdefault("rows", []).extend(i for i in ids if i not in env["rows"])
                        groups.append(ids)
                    env["pending"] = {"seq": next_seq(), "kind": "dfsm_rows",
                                      "points": [dict(p) for p in tr.points or (tr.point,)], "rows": groups}
                    changed = True
                    continue
            if driver is None:
                driver = plan.new_driver()
            req = driver.ask()
            changed = True
            if req.kind == "done":
                return _finish(ctx, s, study_id, token, snap, env, driver, plan)
            if req.kind in ("lf", "lf_subproblem"):
                env["pending"] = {"seq": next_seq(), "kind": req.kind, "request_id": req.id}
                env["lf_reply"] = None
                continue
            if req.kind != "hf":
                raise RuntimeError(f"unknown request kind {req.kind!r}")
            points = [dict(p) for p in req.points]
            groups = []
            for p in points:
                ids = _create_rows(s, plan, snap.team_id, study_id, p)
                new_rows.extend(ids)
                env.setdefault("rows", []).extend(i for i in ids if i not in env["rows"])
                groups.append(ids)
            env["pending"] = {"seq": next_seq(), "kind": "hf", "request_id": req.id, "points": points, "rows": groups}
        raise RuntimeError(f"control step did not settle after {_MAX_LOOPS} requests")


def _wait_hf(ctx: Context, s: Session, study_id: int, token: str, snap: _Snapshot, env: dict, changed: bool,
             driver: Optional[Driver], plan: Plan, rows: Mapping[int, Evaluation], flat: list[int],
             new_rows: list[int], redispatch: bool, out: RecordingDispatcher) -> str:
    pend = env["pending"]
    states = [rows[i].state for i in flat]
    progress = {**snap.progress, "phase": "dfsm_training" if pend["kind"] == "dfsm_rows" else "hf",
                "hf_rows": flat, "waiting_on": {st: states.count(st) for st in sorted(set(states))}}
    published: list[int] = []
    if plan.hf_deferred:
        published = _publish_hf_requests(ctx, s, study_id, snap.team_id, plan, pend, rows)
        progress["hf_requests"] = sorted(r.id for r in open_hf_requests(s, snap.team_id, flat))
    else:
        progress.pop("hf_requests", None)
    _persist(ctx, s, study_id, snap, env, changed, driver, plan, progress)
    send = [i for i in dict.fromkeys(flat) if rows[i].state == _EV_PENDING
            and (redispatch or i in new_rows or rows[i].queued_at is None)]
    if plan.hf_deferred:
        send = []  # answered by uploads, never run here
    else:
        send = send[:_hf_room(ctx, s, snap.team_id, exclude=send)]  # the rest is sent as these finish
        if send:
            s.execute(update(Evaluation).where(Evaluation.id.in_(send)).values(queued_at=utcnow())
                      .execution_options(synchronize_session=False))
    if not _release(s, study_id, token, AWAITING):
        return "claim lost"
    if plan.hf_deferred:
        out.recheck = (study_id, list(flat))  # rows answered between our read and our release
        return (f"awaiting {len(flat)} HF row(s) from uploads; published HF request(s) {published}" if published
                else f"awaiting {len(flat)} HF row(s) from uploads of HF request(s) {progress['hf_requests']}")
    if send:
        out.hifi_fanout(study_id, send)
    else:
        # rows another study (or an earlier fan-out) runs: a row that finished between our read
        # and our release found the study running and could not wake it; look again after the commit
        out.recheck = (study_id, list(flat))
    return f"awaiting {len(flat)} HF row(s), sent {len(send)}"


def _note_baseline(env: dict, plan: Plan, points: Iterable[Mapping[str, float]], results: Iterable[Any],
                   fidelity: str) -> None:
    """Keep the metrics of the initial point ``x0`` (the baseline of the optimum) when it is among
    ``points`` (evaluated at ``fidelity``), once."""
    if env.get("baseline") is not None or not plan.x0:
        return
    for p, r in zip(points, results):
        if _same_point(p, plan.x0) and not getattr(r, "reason", None):
            env["baseline"] = {"fidelity": fidelity, "metrics": {k: float(v) for k, v in dict(r.metrics).items()}}
            return


def baseline_of(env: Mapping[str, Any], driver: Driver, plan: Plan, optimum: Mapping[str, Any]) -> dict:
    """The optimum's baseline fields: ``baseline`` (x0 with its objective, constraints and
    feasibility at the fidelity that ranks points, or ``None`` when x0 was not evaluated there)
    and ``improvement`` (relative objective improvement over the baseline, positive = better;
    ``None`` without a baseline or when the baseline objective is 0)."""
    import numpy as np

    from dfsm_core.optimize.problem import make_result

    import json

    b = env.get("baseline")
    if b is None and isinstance(driver, SingleFidelityDriver):
        for key, rec in driver.state_dict().get("archive", {}).items():
            if _same_point(json.loads(key), plan.x0) and rec and not rec.get("reason"):
                b = {"fidelity": driver.fidelity, "metrics": dict(rec.get("metrics") or {})}
                break
    if b is None:
        return {"baseline": None, "improvement": None}
    prob = plan.problem
    metrics = {k: (math.nan if v is None else float(v)) for k, v in b["metrics"].items()}
    try:
        u0 = np.asarray(prob.to_unit(plan.x0, "x0"), float)
        prob = prob.with_scales(metrics)  # automatic scales: user-unit values and feasibility do not depend on them
        r = make_result(prob, u0, metrics, feas_tol=1e-6, success=False, status=0, message="x0", n_lf=0, n_hf=0,
                        nit=0, history=[], fidelity=b["fidelity"])
    except Exception:  # noqa: BLE001 - a metric missing at x0: no baseline rather than no result
        return {"baseline": None, "improvement": None}
    base = {"x": dict(plan.x0), "objective": r.objective if math.isfinite(r.objective) else None,
            "constraints": {k: (v if math.isfinite(v) else None) for k, v in r.constraints.items()},
            "feasible": r.feasible, "fidelity": b["fidelity"]}
    imp = None
    opt_obj = optimum.get("objective")
    if base["objective"] not in (None, 0.0) and isinstance(opt_obj, (int, float)) and math.isfinite(opt_obj):
        sign = -1.0 if prob.objectives[0].sense == "max" else 1.0
        imp = sign * (base["objective"] - float(opt_obj)) / abs(base["objective"])
    return {"baseline": base, "improvement": imp}


def _finish(ctx: Context, s: Session, study_id: int, token: str, snap: _Snapshot, env: dict, driver: Driver,
            plan: Plan) -> str:
    res = driver.result()
    optimum = res.to_dict()
    optimum.pop("history", None)
    optimum.update(baseline_of(env, driver, plan, optimum))
    failed = res.status == -1 or not math.isfinite(res.fun)
    env["phase"] = "done"
    progress = {**snap.progress, "phase": "done", "message": res.message, "optimum": optimum, "waiting_on": None}
    progress.pop("hf_rows", None)
    _persist(ctx, s, study_id, snap, env, True, driver, plan, progress)
    status = FAILED if failed else DONE
    if not _release(s, study_id, token, status, error=res.message if failed else None):
        return "claim lost"
    logger.info("study %s %s: %s", study_id, status, res.message)
    return status


def _finish_failed(ctx: Context, s: Session, study_id: int, token: str, snap: _Snapshot, env: dict,
                   reason: str) -> str:
    progress = {**snap.progress, "phase": "failed", "message": reason, "waiting_on": None}
    snap.version = repo.save_optimizer_state(s, study_id, snap.version, env, progress=progress)
    _release(s, study_id, token, FAILED, error=reason)
    return FAILED
