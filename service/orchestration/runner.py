"""The control loop of a study: ``advance``, the ``lofi`` and ``hifi`` work, and the sweeper.

Every function here takes ids, re-reads the database, is idempotent, and sends follow-up work
only after its transaction committed (through the :class:`~workers.dispatch.Dispatcher` of
the :class:`Context`: Celery, or the in-process executor). The Celery tasks
(:mod:`workers.tasks`) and the embedded executor (:mod:`workers.executor`) are thin shells
around them.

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

import contextlib
import copy
import logging
import math
import os
import shutil
import socket
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any, Callable, Iterable, Mapping, Optional

from sqlalchemy import func, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from service.store import repository as repo
from dfsm_core.cancel import Cancelled, PollingCheck, cancel_scope
from service.store.models import EvalFidelity, EvalState, Evaluation, HFRequest, HFRequestStatus, Study, StudyStatus, Team
from service.store.session import session_scope
from service.store.types import utcnow

from ..store.worker_settings import WorkerSettings
from .dispatch import Dispatcher, RecordingDispatcher, send_once
from .drivers import Driver, driver_from_state
from .plan_cache import PlanCache
from .plans import CaseOutcome, Plan, PlanBuildError

__all__ = ["Context", "advance", "run_lofi", "run_hifi", "sweep", "on_chord_error", "worker_id",
           "ENVELOPE_FORMAT", "new_envelope", "progress_of", "studies_ready", "open_hf_requests"]

logger = logging.getLogger(__name__)

ENVELOPE_FORMAT = 1
RUNNING, QUEUED, AWAITING = StudyStatus.RUNNING.value, StudyStatus.QUEUED.value, StudyStatus.AWAITING_HF.value
DONE, FAILED, CANCELLED = StudyStatus.DONE.value, StudyStatus.FAILED.value, StudyStatus.CANCELLED.value
TERMINAL = repo.TERMINAL_STUDY_STATUSES
_EV_DONE, _EV_FAILED, _EV_PENDING, _EV_RUNNING = (EvalState.DONE.value, EvalState.FAILED.value,
                                                  EvalState.PENDING.value, EvalState.RUNNING.value)
_LOFI_KINDS = ("lf", "lf_subproblem", "fit", "ccd")
_EXTERNAL = "external"  # the HF backend whose rows are answered by uploads
_MAX_LOOPS = 10_000

#: Hooks for tests (fault injection): ``name -> callable(stage, **info)``, called at the stages
#: ``control_step`` (claimed, nothing stored yet), ``lofi`` and ``hifi`` (work claimed, not done).
FAULT_HOOKS: dict[str, Callable[..., None]] = {}


def _slow_stages() -> dict[str, float]:
    """``DFSM_TEST_SLOW_STAGES="control_step=3,hifi=2"``: sleep that long at those stages (for the
    worker tests, which kill a worker in the middle of a stage). Unset in production."""
    out = {}
    for item in os.environ.get("DFSM_TEST_SLOW_STAGES", "").split(","):
        name, _, secs = item.partition("=")
        if name.strip() and secs.strip():
            out[name.strip()] = float(secs)
    return out


def _fault(stage: str, **info: Any) -> None:
    delay = _slow_stages().get(stage)
    if delay:
        logger.warning("DFSM_TEST_SLOW_STAGES: sleeping %g s in stage %s %s", delay, stage, info)
        time.sleep(delay)
    failing = [x.strip() for x in os.environ.get("DFSM_TEST_FAIL_STAGES", "").split(",")]
    if stage in failing:
        raise RuntimeError(f"DFSM_TEST_FAIL_STAGES: injected failure in stage {stage}")
    for hook in list(FAULT_HOOKS.values()):
        hook(stage, **info)


def worker_id() -> str:
    """``host:pid`` of this process."""
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass
class Context:
    """What the loop needs: sessions, where to send work, settings, plans, artifacts, identity."""

    sessions: sessionmaker
    dispatcher: Dispatcher
    config: WorkerSettings
    plans: PlanCache = field(default_factory=PlanCache)
    artifacts: Any = None  # service.store.artifacts.ArtifactStore
    worker: str = field(default_factory=worker_id)


# ----------------------------------------------------------------------------- small helpers
class _Heartbeat:
    """Refreshes a claim every ``period`` seconds in a thread (its own sessions) while running."""

    def __init__(self, ctx: Context, beat: Callable[[Session], bool], what: str):
        self.ctx, self.beat, self.what = ctx, beat, what
        self.lost = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"heartbeat {what}", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.ctx.config.heartbeat_s):
            try:
                with session_scope(self.ctx.sessions) as s:
                    if not self.beat(s):
                        if not self.lost:
                            logger.warning("%s: the claim was lost (swept or cancelled); the result will be "
                                           "accepted only if the work is still unfinished", self.what)
                        self.lost = True
            except Exception:  # noqa: BLE001 - a missed beat is not fatal; the next one retries
                logger.warning("%s: heartbeat failed", self.what, exc_info=True)

    def __enter__(self) -> "_Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def _cas_claim(s: Session, study_id: int, expected: str, new: str) -> bool:
    """``claimed_by`` ``expected`` -> ``new`` of a running study (heartbeat refreshed)."""
    r = s.execute(update(Study).where(Study.id == study_id, Study.status == RUNNING, Study.claimed_by == expected)
                  .values(claimed_by=new, heartbeat_at=utcnow()).returning(Study.id)
                  .execution_options(synchronize_session=False))
    return r.first() is not None


def _release(s: Session, study_id: int, token: str, status: str, error: Optional[str] = None) -> bool:
    """Leave the claim ``token`` for ``status``; False when the claim was not ours any more."""
    values: dict[str, Any] = {"status": status, "claimed_by": None}
    if status in TERMINAL:
        values["finished_at"] = utcnow()
    if error is not None:
        values["error"] = error
    r = s.execute(update(Study).where(Study.id == study_id, Study.status == RUNNING, Study.claimed_by == token)
                  .values(**values).returning(Study.id).execution_options(synchronize_session=False))
    return r.first() is not None


def _heartbeat_claim(study_id: int, token: str) -> Callable[[Session], bool]:
    return lambda s: repo.heartbeat_study(s, study_id, token)


def new_envelope() -> dict:
    return {"format": ENVELOPE_FORMAT, "phase": "dfsm", "seq": 0, "dfsm": None, "driver": None,
            "pending": None, "lf_reply": None, "iterations": 0, "rows": []}


def _envelope(state: Optional[Mapping]) -> dict:
    if not state:
        return new_envelope()
    env = copy.deepcopy(dict(state))
    if env.get("format") != ENVELOPE_FORMAT:
        raise PlanBuildError(f"optimizer state format {env.get('format')!r} is not {ENVELOPE_FORMAT}")
    return env


def progress_of(study: Study) -> dict:
    return dict(study.progress or {})


def _model_path(ctx: Context, env: Mapping) -> Optional[str]:
    d = env.get("dfsm")
    if not d or not d.get("artifact"):
        return None
    return str(ctx.artifacts.path(d["artifact"]))


@dataclass
class _Snapshot:
    spec: dict
    state: Optional[dict]
    version: int
    team_id: int
    name: str
    progress: dict


def _fail_study(ctx: Context, study_id: int, token: str, reason: str) -> None:
    logger.error("study %s failed: %s", study_id, reason)
    with session_scope(ctx.sessions) as s:
        if not _release(s, study_id, token, FAILED, error=reason):
            repo.set_study_status(s, study_id, FAILED, expected=[RUNNING, QUEUED, AWAITING], error=reason)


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


def public_reason(exc: BaseException) -> str:
    """What a study's ``error`` says about an exception: its message, without the internal class
    name (``KeyError: 'x'`` -> ``'x'``), unless the message is empty."""
    msg = str(exc).strip()
    if isinstance(exc, KeyError) and msg:
        return f"missing entry {msg}"
    return msg or "internal error (see the worker's log)"


_ACTIVE = (QUEUED, RUNNING, AWAITING)


def _team_has_room(s: Session, team_id: int, study_id: int, limit: int) -> bool:
    """True when fewer than ``limit`` other studies of the team have started and not finished.
    The team's row is locked first (PostgreSQL), so two workers cannot both take the last place."""
    s.execute(select(Team.id).where(Team.id == team_id).with_for_update())
    n = s.scalar(select(func.count()).select_from(Study).where(
        Study.team_id == team_id, Study.id != study_id, Study.started_at.is_not(None), Study.status.in_(_ACTIVE)))
    return int(n or 0) < limit


def _start_held(ctx: Context, team_id: int) -> None:
    """Advance the team's oldest queued studies that never started, as many as have room (the
    ones :func:`advance` held back for the team's limit)."""
    try:
        with session_scope(ctx.sessions) as s:
            running = s.scalar(select(func.count()).select_from(Study).where(
                Study.team_id == team_id, Study.started_at.is_not(None), Study.status.in_(_ACTIVE))) or 0
            room = ctx.config.team_max_running - int(running)
            ids = list(s.scalars(select(Study.id).where(
                Study.team_id == team_id, Study.status == QUEUED, Study.started_at.is_(None))
                .order_by(Study.id).limit(max(0, room)))) if room > 0 else []
    except SQLAlchemyError:
        logger.warning("could not look for held studies of team %s (the sweeper will)", team_id, exc_info=True)
        return
    for sid in ids:
        ctx.dispatcher.advance(sid)


def _rows_by_id(s: Session, ids: Iterable[int]) -> dict[int, Evaluation]:
    ids = [int(i) for i in ids]
    if not ids:
        return {}
    rows = s.scalars(select(Evaluation).where(Evaluation.id.in_(ids)).execution_options(populate_existing=True))
    return {r.id: r for r in rows}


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
    from .study_specs import training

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


def _persist(ctx: Context, s: Session, study_id: int, snap: _Snapshot, env: dict, changed: bool,
             driver: Optional[Driver], plan: Plan, progress: dict) -> None:
    """Save the envelope (optimistic lock), the new iteration rows and the progress."""
    if driver is not None and plan is not None:
        env["driver"] = driver.state_dict()
        _write_iterations(s, study_id, env, driver, plan)
        progress.update(driver.summary())
        progress.update(_best(driver))
    if changed or progress != snap.progress:
        snap.version = repo.save_optimizer_state(s, study_id, snap.version, env, progress=progress)


def _best(driver: Driver) -> dict:
    try:
        res = driver.result()
    except Exception:  # noqa: BLE001 - no result yet
        return {}
    if res is None or not math.isfinite(res.fun):
        return {}
    return {"best": {"x": dict(res.x), "objective": res.objective, "fun": res.fun, "feasible": res.feasible}}


def _write_iterations(s: Session, study_id: int, env: dict, driver: Driver, plan: Plan) -> None:
    history = driver.history()
    start = int(env.get("iterations", 0))
    problem = plan.problem
    for rec in history[start:]:
        center = _unit_point(problem, rec.center)
        payload = rec.to_dict()
        if rec.candidate is not None:
            payload["candidate_x"] = _unit_point(problem, rec.candidate)
        values = _iteration_values(driver, problem, rec)
        if values:
            payload["values"] = values
        repo.append_iteration(s, study_id, rec.iteration, center=center,
                              radius=math.nan if rec.radius is None else float(rec.radius),
                              ratio=rec.ratio, accepted=bool(rec.accepted), merit=rec.merit, payload=payload)
    env["iterations"] = max(start, len(history))


def _iteration_values(driver: Driver, problem, rec) -> dict:
    """Objective and constraint values (user units) the optimizer knew at an iteration's centre
    and candidate, per fidelity: ``{"center": {"high": {"objective": .., "constraints": {..}},
    "low": {..}}, "candidate": {..}}`` (what the dashboard's convergence history plots)."""
    import json

    import numpy as np

    from .drivers import SingleFidelityDriver

    def summary(metrics) -> Optional[dict]:
        if not metrics:
            return None
        m = {k: (math.nan if v is None else float(v)) for k, v in dict(metrics).items()}
        try:
            obj = float(problem.objectives[0].value(m))
        except (KeyError, TypeError, ValueError):
            return None
        fin = lambda v: v if v is not None and math.isfinite(v) else None  # noqa: E731
        return {"objective": fin(obj), "constraints": {c.name: fin(m.get(c.name)) for c in problem.constraints}}

    found: dict = {}
    machine = getattr(driver, "machine", None)
    archive = getattr(machine, "_s", {}).get("archive") if machine is not None else None
    for role, u in (("center", rec.center), ("candidate", rec.candidate)):
        if u is None:
            continue
        u = np.asarray(u, dtype=float)
        out: dict = {}
        if archive:
            for e in archive:
                if np.max(np.abs(np.asarray(e["u"], dtype=float) - u)) <= 1e-9:
                    for fid, key in (("high", "hf"), ("low", "lf")):
                        v = summary(e.get(key))
                        if v is not None:
                            out[fid] = v
                    break
        elif isinstance(driver, SingleFidelityDriver):
            x = problem.from_unit(np.clip(u, 0.0, 1.0))
            for k, r in driver.state_dict().get("archive", {}).items():
                if _same_point(json.loads(k), x):
                    v = summary((r or {}).get("metrics"))
                    if v is not None:
                        out[driver.fidelity] = v
                    break
        if out:
            found[role] = out
    return found


def _unit_point(problem, u) -> dict:
    import numpy as np

    return problem.from_unit(np.clip(np.asarray(u, dtype=float), 0.0, 1.0))


def _handoff_lofi(ctx: Context, s: Session, study_id: int, token: str, snap: _Snapshot, env: dict, changed: bool,
                  driver: Optional[Driver], plan: Plan, out: RecordingDispatcher) -> str:
    pend = env["pending"]
    progress = {**snap.progress, "phase": pend["kind"], "waiting_on": None}
    progress.pop("hf_rows", None)
    _persist(ctx, s, study_id, snap, env, changed, driver, plan, progress)
    lofi_token = f"lofi:{pend['seq']}"
    if _cas_claim(s, study_id, token, lofi_token):
        out.lofi(study_id, pend["seq"])
        return f"lofi {pend['kind']}"
    return "claim lost"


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


def _hf_room(ctx: Context, s: Session, team_id: int, exclude: Iterable[int] = ()) -> int:
    """How many more HF tasks the team may have in the queues (``DFSM_TEAM_MAX_QUEUED_HF`` minus
    its rows running or queued; a row queued longer ago than the redispatch time counts as lost)."""
    cut = repo.db_now(s) - timedelta(seconds=float(ctx.config.redispatch_after_s))
    ex = [int(i) for i in exclude]
    where = [Evaluation.team_id == team_id, Evaluation.backend != _EXTERNAL,
             (Evaluation.state == _EV_RUNNING) | ((Evaluation.state == _EV_PENDING) & (Evaluation.queued_at > cut))]
    if ex:
        where.append(Evaluation.id.not_in(ex))
    busy = s.scalar(select(func.count()).select_from(Evaluation).where(*where)) or 0
    return max(0, int(ctx.config.team_max_queued_hf) - int(busy))


def open_hf_requests(s: Session, team_id: int, evaluation_ids: Iterable[int]) -> list[HFRequest]:
    """The team's pending HF requests that hold any of ``evaluation_ids``."""
    ids = {int(i) for i in evaluation_ids}
    reqs = s.scalars(select(HFRequest).join(Study, Study.id == HFRequest.study_id)
                     .where(Study.team_id == team_id, HFRequest.status == HFRequestStatus.PENDING.value)
                     .order_by(HFRequest.id)).all()
    return [r for r in reqs if ids & {int(i) for i in (r.evaluation_ids or [])}]


def _publish_hf_requests(ctx: Context, s: Session, study_id: int, team_id: int, plan: Plan, pend: Mapping,
                         rows: Mapping[int, Evaluation]) -> list[int]:
    """One HF request per design point of ``pend`` for its pending rows no open request holds."""
    covered = {int(i) for r in open_hf_requests(s, team_id, [i for g in pend["rows"] for i in g])
               for i in r.evaluation_ids}
    created = []
    for point, group in zip(pend["points"], pend["rows"]):
        ids = [i for i in dict.fromkeys(group) if rows[i].state == _EV_PENDING and i not in covered]
        if not ids:
            continue
        req = repo.create_hf_request(s, study_id, ids)
        with tempfile.TemporaryDirectory(prefix="hf-request-") as tmp:
            try:
                with team_fields(ctx, team_id):  # TurbSim cases ship the team's field
                    bundle = plan.write_hf_request(point, [rows[i].load_case for i in ids],
                                                   [rows[i].content_key for i in ids], tmp, request_id=str(req.id))
            except ValueError as exc:  # the point cannot be tuned, the deck cannot be rewritten: its rows fail
                s.delete(req)
                s.flush()
                for i in ids:
                    repo.put_evaluation_result(s, i, _EV_FAILED, reason=f"HF request not published: {exc}")
                logger.warning("study %s: no HF request for %s: %s", study_id, point, exc)
                covered.update(ids)
                continue
            from dfsm_core.hf.external import read_manifest

            manifest = read_manifest(bundle)
            rel, _ = ctx.artifacts.store_file(bundle, "hf_requests")
        repo.attach_hf_bundle(s, req.id, rel, manifest)
        covered.update(ids)
        created.append(req.id)
        logger.info("study %s: published HF request %s (%d case(s))", study_id, req.id, len(ids))
    return created


def _close_hf_requests(s: Session, study_id: int, consumed: Iterable[int]) -> None:
    """Mark the study's answered (``uploaded``) requests whose rows it now consumes ``done``."""
    ids = {int(i) for i in consumed}
    for r in s.scalars(select(HFRequest).where(HFRequest.study_id == study_id,
                                               HFRequest.status == HFRequestStatus.UPLOADED.value)):
        if {int(i) for i in r.evaluation_ids} <= ids:
            repo.set_hf_request_status(s, r.id, HFRequestStatus.DONE.value,
                                       expected=[HFRequestStatus.UPLOADED.value])


def studies_ready(s: Session, team_id: int, evaluation_ids: Iterable[int], *,
                  exclude: Optional[int] = None) -> list[int]:
    """Ids of the team's studies waiting (``awaiting_hf``) on any of ``evaluation_ids`` whose
    rows are now all finished: the ones to advance after those rows were written."""
    ids = {int(i) for i in evaluation_ids}
    targets = []
    for st in s.scalars(select(Study).where(Study.team_id == team_id, Study.status == AWAITING)).all():
        waits = (st.progress or {}).get("hf_rows") or []
        if st.id == exclude or not ids & {int(i) for i in waits}:
            continue
        rows = _rows_by_id(s, waits)
        if all(r.state in (_EV_DONE, _EV_FAILED) for r in rows.values()):
            targets.append(st.id)
    return targets


def _same_point(a: Mapping[str, float], b: Mapping[str, float]) -> bool:
    return set(a) == set(b) and all(math.isclose(float(a[k]), float(b[k]), rel_tol=1e-9, abs_tol=1e-12) for k in a)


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

    from .drivers import SingleFidelityDriver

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


# ----------------------------------------------------------------------------- ccd
class _Abort(Exception):
    """The study was cancelled (or its claim lost) while a long task ran."""


def _step_ccd(ctx: Context, study_id: int, token: str, snap: _Snapshot, env: dict, out: RecordingDispatcher) -> str:
    """Control step of a ``kind: ccd`` study: one ``lofi`` task runs the whole nested sweep
    (:func:`dfsm_core.studies.run_study`), then this step writes the Pareto front.

    The sweep is not split into evaluation rows: its progress is persisted by the task (the
    study's ``progress``), a lost task is swept and run again from the start, and its HF
    evaluations are not shared with other studies (see the module docstring of workers)."""
    with session_scope(ctx.sessions) as s:
        pend = env.get("pending")
        reply = env.get("lf_reply")
        if pend is None:
            env["seq"] = int(env.get("seq", 0)) + 1
            env["phase"] = "ccd"
            env["pending"] = {"seq": env["seq"], "kind": "ccd"}
            env["lf_reply"] = None
            return _handoff_lofi(ctx, s, study_id, token, snap, env, True, None, None, out)  # type: ignore[arg-type]
        if not reply or reply.get("seq") != pend["seq"]:
            return _handoff_lofi(ctx, s, study_id, token, snap, env, False, None, None, out)  # type: ignore[arg-type]
        result = reply["reply"]
        points = [p for p in result["points"] if p["on_front"]]
        repo.replace_pareto_points(s, study_id, [
            {"label": p["label"], "x": p["x"], "objectives": p["objectives"]} for p in points])
        env["phase"] = "done"
        env["pending"] = None
        progress = {**snap.progress, "phase": "done", "message": result["message"], "ccd": result,
                    "optimum": None, "waiting_on": None}
        snap.version = repo.save_optimizer_state(s, study_id, snap.version, env, progress=progress)
        if not _release(s, study_id, token, DONE):
            return "claim lost"
        return DONE


def _ccd_reply(ctx: Context, study_id: int, me: str, snap: _Snapshot) -> dict:
    import warnings

    from dfsm_core.optimize import OptimizeWarning
    from dfsm_core.studies import StudySpec, run_study

    spec = StudySpec.from_dict(snap.spec)
    state = {"last": 0.0, "info": {}, "designs_started": 0}

    def report(event: str, info: dict) -> None:
        if event == "design":
            state["designs_started"] += 1
        state["info"] = {k: v for k, v in info.items() if k != "stats" and not isinstance(v, (dict, list))}
        now = time.monotonic()
        if now - state["last"] < 1.0 and event not in ("design", "done", "dfsm_built"):
            return
        state["last"] = now
        progress = {**snap.progress, "phase": "ccd", "event": event, "event_info": state["info"],
                    "designs_started": state["designs_started"], "designs": len(spec.ccd.designs)}
        with session_scope(ctx.sessions) as s:
            r = s.execute(update(Study).where(Study.id == study_id, Study.status == RUNNING, Study.claimed_by == me)
                          .values(progress=progress, heartbeat_at=utcnow()).returning(Study.id)
                          .execution_options(synchronize_session=False))
            if r.first() is None:
                raise _Abort(f"study {study_id} was cancelled or its claim was lost")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OptimizeWarning)
        res = run_study(spec, report)
    pv = spec.ccd.plant_variable
    on = set()
    for p in res.combined.front_points:
        on.add(id(p))
    points = []
    for k, p in enumerate(res.combined.points):
        w = "-".join(f"{v:g}" for v in (p.weights or {}).values())
        points.append({"label": f"{pv}={p.design:g} w={w} #{k}", "x": {**p.x, pv: p.design},
                       "objectives": dict(p.objectives), "feasible": p.feasible, "weights": p.weights,
                       "design": p.design, "design_index": p.design_index, "on_front": id(p) in on,
                       "converged": p.converged,
                       "message": p.result.message if p.result is not None else None})
    return {"points": points, "designs": list(res.designs), "contributions": {str(k): v for k, v in
                                                                              res.contributions.items()},
            "best_design_index": res.best_design_index, "plant_variable": pv,
            "message": f"nested ccd: {len(res.combined.front)} point(s) on the combined front of "
                       f"{len(res.combined.points)} over {len(res.designs)} design(s)"}


# ----------------------------------------------------------------------------- lofi
def run_lofi(ctx: Context, study_id: int, seq: int) -> str:
    """The LF work of the pending request ``seq``: a subproblem, LF points, or the DFSM fit."""
    token = f"lofi:{seq}"
    me = f"{token}@{ctx.worker}"
    with session_scope(ctx.sessions) as s:
        try:
            st = repo.get_study(s, study_id)
        except repo.NotFound:
            return "missing"
        if st.status != RUNNING or st.claimed_by != token:
            return "skipped"  # done already, taken by another delivery, cancelled or swept
        if not _cas_claim(s, study_id, token, me):
            return "skipped"
        snap = _Snapshot(dict(st.spec), copy.deepcopy(st.optimizer_state), st.state_version, st.team_id, st.name,
                         dict(st.progress or {}))
    env = _envelope(snap.state)
    pend = env.get("pending")
    if not pend or pend.get("seq") != seq or pend["kind"] not in _LOFI_KINDS:
        with session_scope(ctx.sessions) as s:
            _release(s, study_id, me, QUEUED)
        ctx.dispatcher.advance(study_id)
        return "stale request"
    stop = PollingCheck(lambda: not _holds(ctx, study_id, me), ctx.config.cancel_poll_s)
    try:
        with _Heartbeat(ctx, _heartbeat_claim(study_id, me), f"study {study_id} LF work {seq}"), cancel_scope(stop), \
                team_fields(ctx, snap.team_id):
            _fault("lofi", study_id=study_id, kind=pend["kind"])
            if pend["kind"] == "fit":
                reply = {"seq": seq, "model": _fit(ctx, study_id, snap, env)}
            elif pend["kind"] == "ccd":
                reply = {"seq": seq, "reply": _ccd_reply(ctx, study_id, me, snap)}
            else:
                reply = {"seq": seq, "reply": _lf_reply(ctx, snap, env, pend)}
    except _Abort as exc:
        logger.info("study %s: %s; the sweep stops", study_id, exc)
        return "aborted"
    except Cancelled:
        logger.info("study %s: LF work %s stopped: the study was cancelled (or its claim lost)", study_id, seq)
        return "cancelled"
    except SQLAlchemyError:
        raise
    except Exception as exc:  # noqa: BLE001
        logger.exception("study %s: LF work failed", study_id)
        _fail_study(ctx, study_id, me, f"low-fidelity work failed: {public_reason(exc)}")
        _start_held(ctx, snap.team_id)
        return "failed"
    report = reply["model"].pop("report", None) if pend["kind"] == "fit" and isinstance(reply.get("model"), dict) else None
    env["lf_reply"] = reply
    try:
        with session_scope(ctx.sessions) as s:
            if pend["kind"] == "fit":
                _record_model(s, study_id, snap, reply["model"], report)
            repo.save_optimizer_state(s, study_id, snap.version, env)
            released = _release(s, study_id, me, QUEUED)
    except repo.StaleVersion as exc:
        logger.warning("lofi: %s", exc)
        return "stale"
    if released:
        ctx.dispatcher.advance(study_id)
        return "stored"
    return "claim lost"


def _holds(ctx: Context, study_id: int, token: str) -> bool:
    """True while the study is running under the claim ``token`` (not cancelled, not swept)."""
    with session_scope(ctx.sessions) as s:
        st = s.scalar(select(Study.status).where(Study.id == study_id, Study.claimed_by == token))
        return st == RUNNING


def _lf_reply(ctx: Context, snap: _Snapshot, env: dict, pend: Mapping) -> Any:
    plan = ctx.plans.get(snap.spec, _model_path(ctx, env))
    driver = driver_from_state(env["driver"])
    req = driver.ask()  # the pending request (no state change)
    if req.id != pend["request_id"] or req.kind != pend["kind"]:
        raise RuntimeError(f"the driver's pending request {req.id} ({req.kind}) is not the envelope's "
                           f"{pend['request_id']} ({pend['kind']})")
    if req.kind == "lf_subproblem":
        return plan.solver(req.subproblem, plan).to_dict()
    return [r.to_dict() for r in plan.evaluate_lf([dict(p) for p in req.points])]


class _StoredRuns:
    """Stands in for the evaluator in :func:`dfsm_core.studies.fit_dfsm_at`: its "simulation"
    returns the training runs the HF rows stored, so the fit (FitSpec defaults, stability
    retries with other margins) is exactly the library's, on exactly the same runs."""

    def __init__(self, runs: list, load_cases: Any, by_point: Optional[list] = None):
        self.runs = runs
        self.load_cases = load_cases
        self.training: list = []
        self._by_point = by_point  # [(point, runs)] of a training design, in order

    def simulate_runs(self, point: Mapping[str, float], fidelity: str = "high", **kw: Any):
        from dfsm_core.optimize import EvalResult

        runs = self.runs
        if self._by_point is not None:
            runs = next(rs for p, rs in self._by_point if p == dict(point))
        return EvalResult(metrics={"stored_runs": float(len(runs))}), list(runs)


def _fit(ctx: Context, study_id: int, snap: _Snapshot, env: dict) -> dict:
    from dfsm_core.studies import fit_dfsm_at

    from ..store.series import load_series
    from .study_specs import training

    tr = training(snap.spec)
    if tr is None:
        raise RuntimeError("the study needs no DFSM fit")
    ids = (env.get("dfsm") or {}).get("rows") or []
    groups = (env.get("dfsm") or {}).get("groups") or [ids]
    points = (env.get("dfsm") or {}).get("points") or [tr.point]
    with session_scope(ctx.sessions) as s:
        rows = _rows_by_id(s, ids)
        paths = {}
        for i in ids:
            art = (rows[i].artifacts or {}).get("timeseries") if i in rows else None
            if not art:
                raise RuntimeError(f"training row {i} has no stored time series")
            paths[i] = art
    runs = {i: load_series(ctx.artifacts, p) for i, p in paths.items()}
    by_point = [(p, [runs[i] for i in g]) for p, g in zip(points, groups)]
    t0 = time.perf_counter()
    model, info = fit_dfsm_at(_StoredRuns(list(runs.values()), tr.load_cases, by_point), points, fit=dict(tr.fit))
    fit_s = time.perf_counter() - t0
    rel = _store_model(ctx, model)
    return {"artifact": rel, "fingerprint": model.fingerprint(), "fit_s": fit_s, "rows": ids,
            "margin": info.get("margin"), "max_real_eig_grid": float(info.get("max_real_eig_grid", math.nan)),
            "winds": [float(w) for w in model.winds],
            # the training design's points; the full fit report (split by point: x_init,
            # design_1, ...) goes to the model row only, not the optimizer state
            "points": info.get("points"), "report": model.report}


def _store_model(ctx: Context, model) -> str:
    import hashlib

    from service.store.artifacts import ArtifactStore

    store = ctx.artifacts.ensure()
    with tempfile.TemporaryDirectory(dir=store.root / store.STAGING) as tmp:
        path = model.save(os.path.join(tmp, "model.dfsm.npz"))
        sha = hashlib.sha256(open(path, "rb").read()).hexdigest()
        rel = ArtifactStore.content_name("models", sha, ".dfsm.npz")
        store.put(path, rel)
    return rel


def _jsonable_report(report: Optional[Mapping]) -> dict:
    """The model's fit report as plain JSON (non-finite numbers as None); {} without one."""
    import json

    if not report:
        return {}
    return json.loads(json.dumps(report, default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v)),
                      parse_constant=lambda c: None)


def _record_model(s: Session, study_id: int, snap: _Snapshot, model: Mapping,
                  report: Optional[Mapping] = None) -> None:
    """A ``dfsm_models`` row for the fitted model, linked from the study."""
    from .study_specs import training

    tr = training(snap.spec)
    row = repo.create_model(s, snap.team_id, f"{snap.name} (fitted by study {study_id})",
                            {"training": {"point": tr.point, "points": [dict(p) for p in tr.points],
                                          "load_cases": tr.load_cases.to_dict(), "fit": tr.fit},
                             "study_id": study_id})
    repo.claim_model(s, row.id, f"study {study_id}")
    repo.finish_model(s, row.id, "done", fit_report={**{k: v for k, v in model.items() if k != "rows"},
                                                     **_jsonable_report(report)},
                      artifact_path=model["artifact"], fingerprint=model["fingerprint"])
    s.execute(update(Study).where(Study.id == study_id).values(model_id=row.id)
              .execution_options(synchronize_session=False))


# ----------------------------------------------------------------------------- hifi
def team_fields(ctx: Context, team_id: int):
    """The team's TurbSim field store for the block (``<artifacts>/turbsim/team-<id>/``):
    every study of a team shares its fields (made once per load case and TurbSim version)."""
    from dfsm_core import turbsim

    if ctx.artifacts is None:
        return contextlib.nullcontext(turbsim.current_store())
    return turbsim.use_store(turbsim.FieldStore(ctx.artifacts.root / "turbsim" / f"team-{int(team_id)}"))


def _hf_unwanted(ctx: Context, evaluation_id: int, study_id: int) -> bool:
    """True when no unfinished study wants the row any more: its study finished or was
    cancelled, and no other study of the team waits on it (the HF cache is shared)."""
    with session_scope(ctx.sessions) as s:
        st = s.get(Study, study_id)
        if st is not None and st.status not in TERMINAL:
            return False
        row = s.get(Evaluation, evaluation_id)
        if row is None:
            return True
        return not _studies_waiting_on(s, evaluation_id, row.team_id)


def _staging_folder(ctx: Context, stack: contextlib.ExitStack, evaluation_id: int) -> str:
    """The HF task's work folder: in the artifact store's staging area, named after this worker
    process (``hifi-<host>-<pid>-<evaluation>-``), so that the sweeper can remove the folder of
    a killed task (:func:`sweep_staging`)."""
    if ctx.artifacts is None:
        return stack.enter_context(tempfile.TemporaryDirectory(prefix="dfsm-hf-"))
    root = ctx.artifacts.ensure().root / ctx.artifacts.STAGING
    folder = tempfile.mkdtemp(prefix=f"hifi-{socket.gethostname()}-{os.getpid()}-{evaluation_id}-", dir=root)
    stack.callback(shutil.rmtree, folder, True)
    return folder


def run_hifi(ctx: Context, evaluation_id: int, study_id: int, in_chord: bool = False) -> str:
    """Run one HF evaluation row (a point at one load case) for ``study_id``; idempotent.

    While it runs, a cancel check (:mod:`dfsm_core.cancel`, asked every ``DFSM_CANCEL_POLL_S``)
    stops the simulation (or kills OpenFAST) once no unfinished study wants the row; the row
    then goes back to ``pending`` (not failed: a later study or a resume may want it)."""
    me = f"hifi@{ctx.worker}"
    with session_scope(ctx.sessions) as s:
        try:
            row = repo.get_evaluation(s, evaluation_id)
        except repo.NotFound:
            return "missing"
        s.execute(update(Evaluation).where(Evaluation.id == evaluation_id, Evaluation.queued_at.is_not(None))
                  .values(queued_at=None).execution_options(synchronize_session=False))  # the message is taken
        if row.state in (_EV_DONE, _EV_FAILED):
            outcome = "finished already"
            team_id = row.team_id
            claimed = None
        elif row.backend == _EXTERNAL:
            return "skipped: the row is answered by the upload of an HF request"
        else:
            try:
                st = repo.get_study(s, study_id)
            except repo.NotFound:
                st = None
            if (st is None or st.status in TERMINAL) and not _studies_waiting_on(s, evaluation_id, row.team_id):
                return "skipped: the study is gone or finished"  # cooperative cancellation
            if st is None or st.status in TERMINAL:
                st = s.get(Study, _studies_waiting_on(s, evaluation_id, row.team_id)[0])
            claimed = repo.claim_evaluation(s, evaluation_id, me)
            if claimed is None:
                return "busy"  # another worker runs it (or it just finished)
            team_id = row.team_id
            snap = (dict(st.spec), copy.deepcopy(st.optimizer_state), dict(claimed.design_point),
                    copy.deepcopy(claimed.load_case))
    if claimed is not None:
        spec, state, point, load_case = snap
        stop = PollingCheck(lambda: _hf_unwanted(ctx, evaluation_id, study_id), ctx.config.cancel_poll_s)
        try:
            with _Heartbeat(ctx, lambda s: repo.heartbeat_evaluation(s, evaluation_id, me),
                            f"evaluation {evaluation_id}"):
                _fault("hifi", evaluation_id=evaluation_id, study_id=study_id)
                plan = ctx.plans.get(spec, None)
                with contextlib.ExitStack() as stack:
                    workdir = _staging_folder(ctx, stack, evaluation_id)
                    try:
                        with cancel_scope(stop), team_fields(ctx, team_id):
                            result = plan.run_hf_case(point, load_case, workdir=str(workdir))
                    except Exception as exc:  # noqa: BLE001 - a simulation error fails this row alone
                        if type(exc).__name__ in ("SoftTimeLimitExceeded", "TimeLimitExceeded"):
                            result = CaseOutcome.fail(f"time limit exceeded ({ctx.config.hf_time_limit_s:g} s)")
                        else:
                            logger.warning("evaluation %s failed", evaluation_id, exc_info=True)
                            result = CaseOutcome.fail(public_reason(exc))
                    artifacts = None
                    if ctx.artifacts is not None and (result.series is not None or result.files):
                        from ..store.series import store_series

                        artifacts = {}
                        if result.series is not None:
                            artifacts["timeseries"] = store_series(ctx.artifacts, result.series)
                        for role, path in result.files.items():  # e.g. the OpenFAST output and log
                            if os.path.isfile(path):
                                artifacts[role] = ctx.artifacts.store_file(path, "hf_outputs")[0]
        except Cancelled:
            logger.info("evaluation %s: cancelled (no unfinished study wants it); the row is pending again",
                        evaluation_id)
            with session_scope(ctx.sessions) as s:
                repo.release_evaluation(s, evaluation_id, me)
            return "cancelled"
        except SQLAlchemyError:
            raise  # the row stays running; its heartbeat stops and the sweeper puts it back
        except Exception as exc:
            # the task itself broke (not the simulation): fail the row with the reason, then
            # raise so that Celery records the failure (the chord's error callback advances the study)
            logger.exception("HF task of evaluation %s failed", evaluation_id)
            with session_scope(ctx.sessions) as s:
                repo.put_evaluation_result(s, evaluation_id, _EV_FAILED,
                                           reason=f"HF task failed: {public_reason(exc)}")
            _notify(ctx, evaluation_id, team_id, study_id, in_chord)
            raise
        with session_scope(ctx.sessions) as s:
            if result.failed:
                reason = (result.reason or "failed").replace("\x00", "")  # PostgreSQL text holds no NUL
                repo.put_evaluation_result(s, evaluation_id, _EV_FAILED, reason=reason, artifacts=artifacts)
            else:
                repo.put_evaluation_result(s, evaluation_id, _EV_DONE, metrics=result.metrics, artifacts=artifacts)
        outcome = "failed" if result.failed else "done"
    _notify(ctx, evaluation_id, team_id, study_id, in_chord)
    return outcome


def _notify(ctx: Context, evaluation_id: int, team_id: int, study_id: int, in_chord: bool) -> None:
    """Advance the studies waiting on this row whose rows are all finished (the chord's own study
    is advanced by the chord callback), and the team's studies with HF rows never sent for the
    team's limit of queued HF tasks (a place is free now)."""
    with session_scope(ctx.sessions) as s:
        targets = studies_ready(s, team_id, [evaluation_id], exclude=study_id if in_chord else None)
        targets += [t for t in _studies_with_unsent_rows(s, team_id) if t not in targets and t != study_id]
    for t in targets:
        ctx.dispatcher.advance(t)


def _studies_with_unsent_rows(s: Session, team_id: int) -> list[int]:
    """The team's studies waiting (``awaiting_hf``) on a pending row no task was sent for."""
    out = []
    for st in s.scalars(select(Study).where(Study.team_id == team_id, Study.status == AWAITING)).all():
        ids = [int(i) for i in (st.progress or {}).get("hf_rows") or []]
        if ids and s.scalar(select(func.count()).select_from(Evaluation).where(
                Evaluation.id.in_(ids), Evaluation.state == _EV_PENDING, Evaluation.queued_at.is_(None),
                Evaluation.backend != _EXTERNAL)):
            out.append(st.id)
    return out


def on_chord_error(ctx: Context, study_id: int, exc: Any = None) -> None:
    """A header task of a study's HF fan-out raised: log it and advance the study anyway.

    The task marks its row failed itself whenever it can (simulation errors, time limits);
    a row it could not mark (database down, worker killed) stays ``running`` until the
    sweeper puts it back, so the study never hangs on a lost callback.
    """
    logger.error("HF fan-out of study %s: a task failed (%s); advancing the study", study_id, exc)
    ctx.dispatcher.advance(study_id)


# ----------------------------------------------------------------------------- sweeper
def sweep(ctx: Context) -> dict:
    """Put lost work back and nudge idle studies; returns what it did (ids)."""
    cfg = ctx.config
    report: dict[str, list] = {"evaluations_requeued": [], "evaluations_failed": [], "studies_requeued": [],
                               "studies_failed": [], "kicked": [], "redispatched": []}
    sends: list[tuple] = []
    with session_scope(ctx.sessions) as s:
        ev = repo.sweep_stale_evaluations(s, cfg.stale_after_s, cfg.max_attempts)
        st = repo.sweep_stale_studies(s, cfg.stale_after_s, cfg.max_attempts)
        report["evaluations_requeued"], report["evaluations_failed"] = ev.requeued, ev.failed
        report["studies_requeued"], report["studies_failed"] = st.requeued, st.failed
        for eid in ev.requeued:
            row = s.get(Evaluation, eid)
            target = row.study_id if row is not None else None
            target = _waiting_study(s, eid, row.team_id) if target is None or _terminal(s, target) else target
            if target is not None:
                sends.append(("hifi", eid, target))
        for eid in ev.failed:
            row = s.get(Evaluation, eid)
            for sid in _studies_waiting_on(s, eid, row.team_id if row is not None else None):
                sends.append(("advance", sid, False))
        for sid in st.requeued:
            sends.append(("advance", sid, False))
        now = repo.db_now(s)
        kick_cut = now - timedelta(seconds=cfg.kick_after_s)
        redo_cut = now - timedelta(seconds=cfg.redispatch_after_s)
        for row in s.scalars(select(Study).where(Study.status == QUEUED, Study.updated_at < kick_cut)):
            sends.append(("advance", row.id, False))
            report["kicked"].append(row.id)
        for row in s.scalars(select(Study).where(Study.status == AWAITING, Study.updated_at < kick_cut)):
            ids = (row.progress or {}).get("hf_rows") or []
            rows = _rows_by_id(s, ids)
            states = [r.state for r in rows.values()]
            if all(x in (_EV_DONE, _EV_FAILED) for x in states):
                sends.append(("advance", row.id, False))
                report["kicked"].append(row.id)
            elif _EV_RUNNING not in states and row.updated_at < redo_cut:
                sends.append(("advance", row.id, True))
                report["redispatched"].append(row.id)
    seen = set()
    for call in sends:
        if call in seen:
            continue
        seen.add(call)
        name, *args = call
        send_once(ctx.dispatcher, name, *args)  # never a second copy of a message still queued
    report["staging_removed"] = sweep_staging(ctx)
    if any(report.values()):
        logger.info("sweeper: %s", {k: v for k, v in report.items() if v})
    return report


def sweep_staging(ctx: Context) -> list[str]:
    """Remove the work folders of HF tasks killed on this host (``hifi-<host>-<pid>-...`` whose
    process is gone), and any staging folder older than the visibility timeout (no task or
    upload lives that long). Returns the names removed."""
    if ctx.artifacts is None:
        return []
    root = ctx.artifacts.root / ctx.artifacts.STAGING
    if not root.is_dir():
        return []
    host = socket.gethostname()
    too_old = time.time() - float(ctx.config.visibility_timeout_s or 86400.0)
    removed = []
    for entry in root.iterdir():
        try:
            if not entry.is_dir() or entry.is_symlink():
                continue
            dead = False
            parts = entry.name.split("-")
            if entry.name.startswith(f"hifi-{host}-") and len(parts) >= 4 and parts[-3].isdigit():
                dead = not _pid_alive(int(parts[-3]))
            if dead or entry.stat().st_mtime < too_old:
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry.name)
        except OSError:
            continue
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _terminal(s: Session, study_id: int) -> bool:
    st = s.get(Study, study_id)
    return st is None or st.status in TERMINAL


def _studies_waiting_on(s: Session, evaluation_id: int, team_id: Optional[int]) -> list[int]:
    where = [Study.status == AWAITING] + ([Study.team_id == team_id] if team_id is not None else [])
    return [st.id for st in s.scalars(select(Study).where(*where))
            if evaluation_id in ((st.progress or {}).get("hf_rows") or [])]


def _waiting_study(s: Session, evaluation_id: int, team_id: int) -> Optional[int]:
    ids = _studies_waiting_on(s, evaluation_id, team_id)
    return ids[0] if ids else None
