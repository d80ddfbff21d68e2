"""A ``ccd`` study (nested control co-design) as one ``lofi`` task: the sweep runs in-process,
its HF evaluations are the team's rows (cached and shared)."""
from __future__ import annotations

import time

from sqlalchemy import update

from service.store import repository as repo
from service.store.models import Study
from service.store.session import session_scope
from service.store.types import utcnow

from .dispatch import RecordingDispatcher
from .context import DONE, RUNNING, _release
from .persist import _handoff_lofi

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
