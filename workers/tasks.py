"""Celery tasks: thin shells that call :mod:`service.orchestration.runner` with ids.

=====================  ========  ===========================================================
task                   queue     body
=====================  ========  ===========================================================
``dfsm.advance``       control   :func:`service.orchestration.runner.advance` (one control step)
``dfsm.lofi``          lofi      :func:`service.orchestration.runner.run_lofi` (subproblem, LF points, fit)
``dfsm.hifi``          hifi      :func:`service.orchestration.runner.run_hifi` (one point at one load case)
``dfsm.hf_chord_error``  control  error callback of an HF fan-out: advances the study
``dfsm.sweep``         control   :func:`service.orchestration.runner.sweep` (also a timer in each worker)
``dfsm.fit_model``     lofi      :func:`service.orchestration.model_fits.run_model_fit` (a DFSM model asked
                                 for over the API, fitted on the team's datasets)
=====================  ========  ===========================================================

Every task takes ids, re-reads the database and is idempotent; none ever calls ``.get()``
on another task. The process-wide :func:`context` (engine, dispatcher, plan cache, artifact
store) is created on first use in each (pool) process.
"""
from __future__ import annotations

import logging
import os
import threading
from typing import Any, Optional

from celery import current_app, shared_task

from service.orchestration.model_fits import run_model_fit, sweep_models
from service.orchestration.context import Context
from service.orchestration.hifi import on_chord_error, run_hifi
from service.orchestration.lofi import run_lofi
from service.orchestration.runner import advance
from service.orchestration.sweeper import sweep
from service.store.artifacts import ArtifactStore
from service.store.session import make_engine, make_session_factory
from service.store.settings import get_settings
from service.store.worker_settings import get_worker_settings

from .dispatch import CeleryDispatcher, taken

__all__ = ["advance_task", "lofi_task", "hifi_task", "hf_chord_error", "sweep_task", "context", "reset_context"]

logger = logging.getLogger(__name__)

_lock = threading.Lock()
_ctx: dict[str, Any] = {}


def context():
    """The :class:`~service.orchestration.runner.Context` of this process (created on first use)."""
    pid = os.getpid()
    with _lock:
        ctx = _ctx.get("ctx")
        if ctx is not None and _ctx.get("pid") == pid:
            return ctx
        settings = get_settings()
        old = _ctx.get("engine")
        if old is not None:
            old.dispose(close=False)  # inherited over fork: leave the parent's connections alone
        engine = make_engine(settings.database_url)
        ctx = Context(sessions=make_session_factory(engine), dispatcher=CeleryDispatcher(current_app._get_current_object()),
                      config=get_worker_settings(), artifacts=ArtifactStore(settings.artifact_dir).ensure())
        _ctx.update(ctx=ctx, pid=pid, engine=engine)
        return ctx


def reset_context() -> None:
    """Forget the context (called in every new pool process)."""
    with _lock:
        eng = _ctx.pop("engine", None)
        _ctx.pop("ctx", None)
        _ctx.pop("pid", None)
        if eng is not None:
            eng.dispose(close=False)


_W = get_worker_settings()
_LF = {"time_limit": _W.lf_time_limit_s, "soft_time_limit": _W.lf_soft_limit_s}
_HF = {"time_limit": _W.hf_time_limit_s, "soft_time_limit": _W.hf_soft_limit_s}
# lofi also runs whole ccd sweeps (HF in process): it gets the longer of the two limits
_LOFI = _HF if _W.hf_time_limit_s >= _W.lf_time_limit_s else _LF


@shared_task(name="dfsm.advance", acks_late=True, ignore_result=True, **_LF)
def advance_task(study_id: int, redispatch: bool = False) -> str:
    taken(current_app, "advance", int(study_id), bool(redispatch))
    return advance(context(), int(study_id), bool(redispatch))


@shared_task(name="dfsm.lofi", acks_late=True, ignore_result=True, **_LOFI)
def lofi_task(study_id: int, seq: int) -> str:
    return run_lofi(context(), int(study_id), int(seq))


@shared_task(name="dfsm.hifi", acks_late=True, ignore_result=False, **_HF)
def hifi_task(evaluation_id: int, study_id: int, in_chord: bool = False) -> str:
    if not in_chord:
        taken(current_app, "hifi", int(evaluation_id), int(study_id))
    return run_hifi(context(), int(evaluation_id), int(study_id), bool(in_chord))


@shared_task(name="dfsm.hf_chord_error", ignore_result=True)
def hf_chord_error(request: Any, exc: Any, traceback: Any, study_id: int) -> None:
    """Error callback of an HF chord (called by Celery as ``errback(request, exc, traceback)``)."""
    on_chord_error(context(), int(study_id), exc)


@shared_task(name="dfsm.sweep", ignore_result=True, **_LF)
def sweep_task() -> Optional[dict]:
    report = sweep(context())
    sweep_models(context())
    return report


@shared_task(name="dfsm.fit_model", acks_late=True, ignore_result=True, **_LF)
def fit_model_task(model_id: int) -> str:
    return run_model_fit(context(), int(model_id))


__all__.append("fit_model_task")
