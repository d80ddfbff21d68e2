"""Saving a control step: the envelope (optimistic lock), the iteration rows, the progress,
and the hand-off of the study to its ``lofi`` work."""
from __future__ import annotations

import math
from typing import Optional

from sqlalchemy.orm import Session

from service.store import repository as repo

from .dispatch import RecordingDispatcher
from .drivers import Driver
from .plans import Plan
from .context import _cas_claim, _same_point
from .drivers import SingleFidelityDriver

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
