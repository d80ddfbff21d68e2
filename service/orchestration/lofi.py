"""The ``lofi`` work of a pending request: a trust-region subproblem, a batch of LF points, the
DFSM fit of a study (its model artifact and ``dfsm_models`` row), a whole ``ccd`` study."""
from __future__ import annotations

import copy
import logging
import math
import os
import tempfile
import time
from typing import Any, Mapping, Optional

from sqlalchemy import select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from dfsm_core.cancel import Cancelled, PollingCheck, cancel_scope
from service.store import repository as repo
from service.store.models import Study
from service.store.session import session_scope

from .drivers import driver_from_state
from .ccd import _Abort, _ccd_reply
from .context import (
    QUEUED, RUNNING, _Heartbeat, _LOFI_KINDS, _Snapshot, _cas_claim, _envelope, _fail_study, _fault,
    _heartbeat_claim, _model_path, _release, _rows_by_id, _start_held, public_reason, team_fields,
)
from ..store.series import load_series
from .study_specs import training
from service.store.artifacts import ArtifactStore

__all__ = ["run_lofi"]

logger = logging.getLogger(__name__)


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
