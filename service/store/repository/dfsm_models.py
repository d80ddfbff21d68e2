"""The repository of DFSM models (fits asked for over the API) (:mod:`service.store.repository`)."""
from __future__ import annotations

import logging
from typing import Any, Mapping, Optional

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ..models import DFSMModel, ModelStatus
from ..types import utcnow
from ._base import NotFound, SweepResult, _check_id, _conditional_update, _one_of, _page, _reload, _sweep
from .datasets import get_dataset

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- DFSM models
def create_model(session: Session, team_id: int, name: str, spec: Mapping[str, Any],
                 dataset_id: Optional[int] = None) -> DFSMModel:
    """Queue a surrogate fit.

    Raises
    ------
    NotFound
        ``dataset_id`` is not one of the team's datasets ("Dataset not found").
    """
    if dataset_id is not None:
        get_dataset(session, team_id, dataset_id)
    row = DFSMModel(team_id=team_id, name=name, spec=dict(spec), dataset_id=dataset_id, status=ModelStatus.QUEUED.value)
    session.add(row)
    session.flush()
    return row


def get_model(session: Session, model_id: int, team_id: Optional[int] = None) -> DFSMModel:
    """A model by id; with ``team_id`` only the team's.

    Raises
    ------
    NotFound
        Missing, or another team's ("Model not found").
    """
    _check_id(model_id, "Model not found")
    where = [DFSMModel.id == model_id] + ([DFSMModel.team_id == team_id] if team_id is not None else [])
    row = session.scalar(select(DFSMModel).where(*where))
    if row is None:
        raise NotFound("Model not found")
    return row


def list_models(session: Session, team_id: int, offset: int = 0, limit: int = 100) -> tuple[list[DFSMModel], int]:
    """The team's models, newest first, and their total count. Raises ``ValueError`` for bad paging."""
    return _page(session, DFSMModel, [DFSMModel.team_id == team_id], [DFSMModel.id.desc()], offset, limit)


def claim_model(session: Session, model_id: int, worker: str) -> Optional[DFSMModel]:
    """Move a queued model to running for ``worker``; None if it was not queued (someone else won).

    Raises
    ------
    NotFound
        No such model ("Model not found").
    """
    ids = _conditional_update(
        session, DFSMModel, [DFSMModel.id == model_id, DFSMModel.status == ModelStatus.QUEUED.value],
        {"status": ModelStatus.RUNNING.value, "claimed_by": worker, "heartbeat_at": utcnow(),
         "started_at": func.coalesce(DFSMModel.started_at, utcnow())},
    )
    if not ids:
        get_model(session, model_id)
        return None
    return _reload(session, DFSMModel, model_id)


def heartbeat_model(session: Session, model_id: int, worker: str) -> bool:
    """Refresh the heartbeat of a running fit held by ``worker``; False if it no longer holds it."""
    return bool(_conditional_update(
        session, DFSMModel,
        [DFSMModel.id == model_id, DFSMModel.status == ModelStatus.RUNNING.value, DFSMModel.claimed_by == worker],
        {"heartbeat_at": utcnow()},
    ))


def finish_model(session: Session, model_id: int, status: str, *, fit_report: Optional[Mapping[str, Any]] = None,
                 artifact_path: Optional[str] = None, fingerprint: Optional[str] = None,
                 error: Optional[str] = None) -> bool:
    """Record the outcome of a fit (``done`` or ``failed``); False (logged no-op) if already finished.

    Raises
    ------
    ValueError
        ``status`` is not ``done`` or ``failed``.
    NotFound
        No such model ("Model not found").
    """
    status = _one_of(status, ModelStatus, "model status")
    if status not in (ModelStatus.DONE.value, ModelStatus.FAILED.value):
        raise ValueError(f"a fit finishes as done or failed; got {status!r}")
    ids = _conditional_update(
        session, DFSMModel,
        [DFSMModel.id == model_id, DFSMModel.status.in_([ModelStatus.QUEUED.value, ModelStatus.RUNNING.value])],
        {"status": status, "fit_report": None if fit_report is None else dict(fit_report),
         "artifact_path": artifact_path, "fingerprint": fingerprint, "error": error, "finished_at": utcnow()},
    )
    if ids:
        return True
    row = get_model(session, model_id)
    logger.info("model %s is already %s; second result ignored", model_id, row.status)
    return False


# --------------------------------------------------------------------------- DFSM model fits (sweeper)
def sweep_stale_models(session: Session, stale_after_s: float, max_attempts: int) -> SweepResult:
    """As :func:`sweep_stale_evaluations` for running model fits (back to ``queued``, or
    ``failed`` with ``error`` set). Raises ``ValueError`` for negative arguments."""
    return _sweep(session, DFSMModel, ModelStatus.RUNNING.value, ModelStatus.QUEUED.value, ModelStatus.FAILED.value,
                  "error", stale_after_s, max_attempts, {})


