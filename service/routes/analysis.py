"""Derived views of an evaluation for the dashboard and any client: PSDs, and the DFSM's
replay of the same design point and load case (HF and LF side by side).

- ``GET /v1/evaluations/{id}/psd?signals=a,b&transient=100``: Welch power spectral densities
  (``scipy.signal.welch``, 60 s Hann segments, half overlap) of the stored HF time series after
  the transient [signal unit^2/Hz]; frequency [Hz].
- ``GET /v1/evaluations/{id}/dfsm?signals=a,b&every=n``: the study's DFSM (its fitted or stored
  model) with the vectorized ROSCO at the evaluation's design point and load case: the time
  series (SI) and their PSDs, like the two routes above. 404 when the study has no DFSM (a
  high-fidelity-only study) or the evaluation belongs to no study.
"""
from __future__ import annotations

from typing import Annotated, Any, Optional

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from ..store import repository as repo
from ..store.models import DFSMModel, Study, Team
from ..deps import IdPath
from ..schemas.common import ErrorPublic
from ..schemas.studies import finite_or_none
from .studies import BearerCredentials, current_team
from service.store.series import load_series
from service.orchestration.study_specs import plan_from_spec

__all__ = ["router", "psd_of"]

router = APIRouter(prefix="/evaluations", tags=["evaluations"], responses={401: {"model": ErrorPublic}})

_SIGNALS = Query(description="Comma-separated signal names (default: generator speed, blade pitch, tower-base "
                             "moment, platform pitch, power).")
DEFAULT_SIGNALS = ("gen_speed", "pitch", "twr_bs_my", "ptfm_pitch", "gen_power")


def _names(signals: Optional[str], available) -> list[str]:
    if signals:
        names = [s.strip() for s in signals.split(",") if s.strip()]
        unknown = [n for n in names if n not in available]
        if unknown:
            raise ValueError(f"signals: unknown signal {unknown[0]!r}; the run has {sorted(available)}")
        return names
    return [n for n in DEFAULT_SIGNALS if n in available]


def psd_of(time: np.ndarray, data: dict, names: list[str], transient: float) -> dict:
    """Welch PSDs of ``data[name]`` after ``transient`` seconds: ``{frequency, signals, units}``."""
    from scipy.signal import welch

    t = np.asarray(time, float)
    keep = t >= t[0] + transient
    if keep.sum() < 64:
        keep = np.ones_like(t, bool)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    nper = int(min(keep.sum(), max(64, round(60.0 / dt))))
    out, freq = {}, None
    for n in names:
        f, p = welch(np.asarray(data[n], float)[keep], fs=1.0 / dt, nperseg=nper, window="hann")
        band = f <= 1.0  # the dynamics of interest (rotor, platform, tower: below 1 Hz)
        freq, out[n] = f[band], p[band]
    return {"frequency": [] if freq is None else freq.tolist(), "signals": {k: v.tolist() for k, v in out.items()},
            "unit": "signal unit^2/Hz", "frequency_unit": "Hz"}


def _evaluation_series(request: Request, session: Session, team: Team, evaluation_id: int):
    store = request.app.state.artifacts
    row = repo.get_evaluation(session, evaluation_id, team_id=team.id)
    rel = (row.artifacts or {}).get("timeseries")
    if not rel or not store.exists(rel):
        raise repo.NotFound("Time series not found")
    return row, load_series(store, rel)


def _transient(row, default: float) -> float:
    lc = row.load_case if isinstance(row.load_case, dict) else {}
    v = lc.get("transient")
    return float(v) if isinstance(v, (int, float)) else default


@router.get("/{evaluation_id}/psd", responses={404: {"model": ErrorPublic}})
async def read_psd(evaluation_id: IdPath, request: Request, credentials: BearerCredentials,
                   signals: Annotated[Optional[str], _SIGNALS] = None,
                   transient: Annotated[Optional[float], Query(ge=0, le=1e6, description="Seconds dropped first [s] "
                                                                               "(default: the load case's).")] = None,
                   ) -> dict[str, Any]:
    """Power spectral densities of an HF evaluation's stored time series."""
    state = request.app.state

    def work():
        session = state.read_sessions()
        try:
            team = current_team(credentials, session, state.settings, request)
            row, ts = _evaluation_series(request, session, team, evaluation_id)
            names = _names(signals, ts.data)
            t0 = _transient(row, 0.0) if transient is None else transient
            return {"evaluation_id": row.id, "transient": t0, **psd_of(ts.time, ts.data, names, t0)}
        finally:
            session.close()

    return finite_or_none(await run_in_threadpool(work))


def _study_model_path(request: Request, session: Session, study: Study) -> Optional[str]:
    store = request.app.state.artifacts
    env = study.optimizer_state or {}
    art = (env.get("dfsm") or {}).get("artifact")
    if art and store.exists(art):
        return str(store.path(art))
    if study.model_id is not None:
        m = session.get(DFSMModel, study.model_id)
        if m is not None and m.artifact_path and store.exists(m.artifact_path):
            return str(store.path(m.artifact_path))
    return None


@router.get("/{evaluation_id}/dfsm", responses={404: {"model": ErrorPublic}})
async def read_dfsm_replay(evaluation_id: IdPath, request: Request, credentials: BearerCredentials,
                           signals: Annotated[Optional[str], _SIGNALS] = None,
                           every: Annotated[int, Query(ge=1, le=10000, description="Every n-th sample.")] = 1,
                           ) -> dict[str, Any]:
    """The study's DFSM at this evaluation's design point and load case (LF beside HF)."""
    state = request.app.state

    def work():
        session = state.read_sessions()
        try:
            team = current_team(credentials, session, state.settings, request)
            row = repo.get_evaluation(session, evaluation_id, team_id=team.id)
            if row.study_id is None:
                raise repo.NotFound("DFSM replay not found: the evaluation belongs to no study")
            study = repo.get_study(session, row.study_id, team_id=team.id)
            if study.kind != "controller":
                raise repo.NotFound("DFSM replay not found: only controller studies replay one evaluation")
            path = _study_model_path(request, session, study)
            if path is None:
                raise repo.NotFound("DFSM replay not found: the study has no DFSM (yet)")
            plan = plan_from_spec(study.spec, path)
            ev = plan.evaluator
            lc = row.load_case if isinstance(row.load_case, dict) else {}
            cases = list(ev.load_cases.cases) if hasattr(ev.load_cases, "cases") else list(ev.load_cases)
            idx = next((i for i, c in enumerate(cases)
                        if abs(float(c.mean_wind) - float(lc.get("mean_wind", -1))) < 1e-9
                        and int(c.seed) == int(lc.get("seed", -1))), None)
            if idx is None:
                raise repo.NotFound("DFSM replay not found: the load case is not one of the study's")
            point = {k: v for k, v in (row.design_point or {}).items() if isinstance(v, (int, float))}
            _, series = ev.simulate_runs(point, "low", store=False)
            ts = series[idx]
            names = _names(signals, ts.data)
            k = max(int(every), 1)
            t0 = _transient(row, 0.0)
            return {"evaluation_id": row.id, "study_id": study.id, "model": "dfsm", "n_samples": int(ts.time[::k].size),
                    "time": ts.time[::k].tolist(), "signals": {n: np.asarray(ts.data[n])[::k].tolist() for n in names},
                    "psd": psd_of(ts.time, ts.data, names, t0)}
        finally:
            session.close()

    return finite_or_none(await run_in_threadpool(work))
