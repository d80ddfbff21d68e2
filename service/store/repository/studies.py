"""The repository of studies (:mod:`service.store.repository`)."""
from __future__ import annotations

import logging
from typing import Any, Iterable, Mapping, Optional

from sqlalchemy import func
from sqlalchemy.orm import Session

from ..models import Study, StudyFidelity, StudyKind, StudyStatus
from ..types import utcnow
from ._base import NotFound, StaleVersion, SweepResult, TERMINAL_STUDY_STATUSES, _NO_STATE, _SQL_GET_STUDY, _check_id, _conditional_update, _one_of, _page, _reload, _sweep
from .dfsm_models import get_model

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- studies
def create_study(session: Session, team_id: int, name: str, kind: str, fidelity: str, spec: Mapping[str, Any],
                 model_id: Optional[int] = None) -> Study:
    """Create a study in status ``queued`` with state version 0.

    Raises
    ------
    ValueError
        Unknown ``kind`` or ``fidelity``, or an empty ``name``.
    NotFound
        ``model_id`` is not one of the team's models ("Model not found").
    """
    kind = _one_of(kind, StudyKind, "study kind")
    fidelity = _one_of(fidelity, StudyFidelity, "study fidelity")
    name = (name or "").strip()
    if not 1 <= len(name) <= 200:
        raise ValueError(f"study name must have 1 to 200 characters; got {len(name)}")
    if model_id is not None:
        get_model(session, model_id, team_id=team_id)
    row = Study(team_id=team_id, name=name, kind=kind, fidelity=fidelity, spec=dict(spec), model_id=model_id,
                status=StudyStatus.QUEUED.value, progress={}, state_version=0)
    session.add(row)
    session.flush()
    return row


def get_study(session: Session, study_id: int, team_id: Optional[int] = None, *, with_state: bool = True) -> Study:
    """A study by id; with ``team_id`` only the team's (workers pass no team).

    ``with_state=False`` leaves the optimizer state (the largest column, which no API
    response shows) unread: it is loaded on first access, while the session is open.

    Raises
    ------
    NotFound
        Missing, or another team's ("Study not found").
    """
    _check_id(study_id, "Study not found")
    params = {"study_id": study_id} if team_id is None else {"study_id": study_id, "team_id": team_id}
    row = session.scalar(_SQL_GET_STUDY[team_id is not None, bool(with_state)], params)
    if row is None:
        raise NotFound("Study not found")
    return row


def list_studies(session: Session, team_id: int, offset: int = 0, limit: int = 100,
                 status: Optional[str] = None) -> tuple[list[Study], int]:
    """The team's studies (optionally of one status), newest first, and their count (the
    optimizer states are not read; see :func:`get_study`).

    Raises
    ------
    ValueError
        Unknown ``status`` or bad paging.
    """
    where = [Study.team_id == team_id]
    if status is not None:
        where.append(Study.status == _one_of(status, StudyStatus, "study status"))
    return _page(session, Study, where, [Study.id.desc()], offset, limit, options=_NO_STATE)


def claim_study(session: Session, study_id: int, worker: str,
                from_statuses: Iterable[str] = (StudyStatus.QUEUED.value,)) -> Optional[Study]:
    """Move a study from one of ``from_statuses`` to ``running`` for ``worker``.

    Returns the study, or None when it was in another status (another worker holds it, or it
    finished or was cancelled).

    Raises
    ------
    NotFound
        No such study ("Study not found").
    """
    allowed = [_one_of(s, StudyStatus, "study status") for s in from_statuses]
    ids = _conditional_update(
        session, Study, [Study.id == study_id, Study.status.in_(allowed)],
        {"status": StudyStatus.RUNNING.value, "claimed_by": worker, "heartbeat_at": utcnow(),
         "started_at": func.coalesce(Study.started_at, utcnow())},
    )
    if not ids:
        get_study(session, study_id)
        return None
    return _reload(session, Study, study_id)


def heartbeat_study(session: Session, study_id: int, worker: str) -> bool:
    """Refresh the heartbeat of a running study held by ``worker``; False if it lost it."""
    return bool(_conditional_update(
        session, Study, [Study.id == study_id, Study.status == StudyStatus.RUNNING.value, Study.claimed_by == worker],
        {"heartbeat_at": utcnow()},
    ))


def set_study_status(session: Session, study_id: int, status: str, *, expected: Optional[Iterable[str]] = None,
                     error: Optional[str] = None) -> bool:
    """Conditionally change a study's status; True if changed.

    ``expected`` (default: any non-terminal status) lists the statuses the change is allowed
    from, so a cancelled or finished study is never revived by a late worker. Terminal
    statuses set ``finished_at``; leaving ``running`` releases the claim.

    Raises
    ------
    ValueError
        Unknown status.
    NotFound
        No such study ("Study not found").
    """
    status = _one_of(status, StudyStatus, "study status")
    if expected is None:
        allowed = [s.value for s in StudyStatus if s.value not in TERMINAL_STUDY_STATUSES]
    else:
        allowed = [_one_of(s, StudyStatus, "study status") for s in expected]
    values: dict[str, Any] = {"status": status}
    if error is not None:
        values["error"] = error
    if status in TERMINAL_STUDY_STATUSES:
        values["finished_at"] = utcnow()
    if status != StudyStatus.RUNNING.value:
        values["claimed_by"] = None
    ids = _conditional_update(session, Study, [Study.id == study_id, Study.status.in_(allowed)], values)
    if not ids:
        row = get_study(session, study_id)
        logger.info("study %s is %s; change to %s ignored", study_id, row.status, status)
        return False
    _reload(session, Study, study_id)
    return True


def request_cancel(session: Session, team_id: int, study_id: int) -> Study:
    """Cancel one of the team's studies (cooperative: workers check the status between steps).

    A study that already finished keeps its status. Returns the study as stored.

    Raises
    ------
    NotFound
        Missing, or another team's ("Study not found").
    """
    get_study(session, study_id, team_id=team_id)
    set_study_status(session, study_id, StudyStatus.CANCELLED.value)
    return _reload(session, Study, study_id)  # type: ignore[return-value]


def save_optimizer_state(session: Session, study_id: int, expected_version: int, state: Mapping[str, Any], *,
                         progress: Optional[Mapping[str, Any]] = None, status: Optional[str] = None) -> int:
    """Save the optimizer's state if nobody saved since ``expected_version``; return the new version.

    The write is ``UPDATE studies SET ..., state_version = state_version + 1 WHERE id = :id AND
    state_version = :expected``: of two workers that read the same version, exactly one saves.
    ``progress`` and ``status`` are written in the same statement when given.

    Raises
    ------
    StaleVersion
        The stored version is not ``expected_version`` (reload and step again).
    NotFound
        No such study ("Study not found").
    ValueError
        Unknown ``status``.
    """
    values: dict[str, Any] = {"optimizer_state": dict(state), "state_version": Study.state_version + 1}
    if progress is not None:
        values["progress"] = dict(progress)
    if status is not None:
        values["status"] = _one_of(status, StudyStatus, "study status")
        if values["status"] in TERMINAL_STUDY_STATUSES:
            values["finished_at"] = utcnow()
    ids = _conditional_update(session, Study, [Study.id == study_id, Study.state_version == expected_version], values)
    if not ids:
        row = get_study(session, study_id)
        raise StaleVersion(study_id, expected_version, row.state_version)
    row = _reload(session, Study, study_id)
    return row.state_version  # type: ignore[union-attr]


def sweep_stale_studies(session: Session, stale_after_s: float, max_attempts: int) -> SweepResult:
    """As :func:`sweep_stale_evaluations` for running studies (back to ``queued``, or ``failed``
    with ``error`` set). Raises ``ValueError`` for negative arguments."""
    return _sweep(session, Study, StudyStatus.RUNNING.value, StudyStatus.QUEUED.value, StudyStatus.FAILED.value,
                  "error", stale_after_s, max_attempts, {})
