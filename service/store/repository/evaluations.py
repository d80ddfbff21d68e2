"""The repository of evaluations (the team's HF cache and claims) (:mod:`service.store.repository`)."""
from __future__ import annotations

import logging
from typing import Any, Mapping, Optional

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..models import EvalFidelity, EvalState, Evaluation
from ..types import utcnow
from ._base import NotFound, SweepResult, _TERMINAL_EVAL, _check_id, _conditional_update, _insert_ignore, _one_of, _page, _reload, _sweep
from .studies import get_study

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- evaluations
def get_or_create_evaluation(session: Session, *, team_id: int, content_key: str, fidelity: str, design_point: Any,
                             load_case: Any, backend: str, backend_version: str,
                             study_id: Optional[int] = None) -> tuple[Evaluation, bool]:
    """The team's evaluation with this content key, created ``pending`` if new; ``(row, created)``.

    ``UNIQUE(team_id, content_key)`` makes this safe under concurrency: of two studies that
    ask for the same point at once, one inserts and both get the same row. A result that any
    earlier study paid for is returned as it is (state ``done``).

    Raises
    ------
    ValueError
        Unknown ``fidelity`` or an empty content key.
    NotFound
        ``study_id`` is not one of the team's studies ("Study not found").
    """
    fidelity = _one_of(fidelity, EvalFidelity, "evaluation fidelity")
    if not content_key:
        raise ValueError("content_key is empty")
    if study_id is not None:
        get_study(session, study_id, team_id=team_id)
    created = _insert_ignore(
        session, Evaluation,
        {"team_id": team_id, "study_id": study_id, "content_key": content_key, "fidelity": fidelity,
         "design_point": design_point, "load_case": load_case, "backend": backend,
         "backend_version": backend_version, "state": EvalState.PENDING.value, "attempts": 0},
        ["team_id", "content_key"],
    )
    row = session.scalar(
        select(Evaluation).where(Evaluation.team_id == team_id, Evaluation.content_key == content_key)
        .execution_options(populate_existing=True)
    )
    return row, created  # type: ignore[return-value]


def get_evaluation(session: Session, evaluation_id: int, team_id: Optional[int] = None) -> Evaluation:
    """An evaluation by id; with ``team_id`` only the team's.

    Raises
    ------
    NotFound
        Missing, or another team's ("Evaluation not found").
    """
    _check_id(evaluation_id, "Evaluation not found")
    where = [Evaluation.id == evaluation_id] + ([Evaluation.team_id == team_id] if team_id is not None else [])
    row = session.scalar(select(Evaluation).where(*where).execution_options(populate_existing=True))
    if row is None:
        raise NotFound("Evaluation not found")
    return row


def find_evaluation(session: Session, team_id: int, content_key: str) -> Optional[Evaluation]:
    """The team's evaluation with this content key, or None (the HF cache lookup)."""
    return session.scalar(select(Evaluation).where(Evaluation.team_id == team_id, Evaluation.content_key == content_key))


def list_evaluations(session: Session, team_id: int, *, study_id: Optional[int] = None, state: Optional[str] = None,
                     fidelity: Optional[str] = None, after_id: Optional[int] = None, offset: int = 0,
                     limit: int = 100) -> tuple[list[Evaluation], int]:
    """The team's evaluations by id (filters optional; ``after_id`` for polling only new ones).

    Raises
    ------
    ValueError
        Unknown ``state``/``fidelity`` or bad paging.
    """
    where = [Evaluation.team_id == team_id]
    if study_id is not None:
        where.append(Evaluation.study_id == study_id)
    if state is not None:
        where.append(Evaluation.state == _one_of(state, EvalState, "evaluation state"))
    if fidelity is not None:
        where.append(Evaluation.fidelity == _one_of(fidelity, EvalFidelity, "evaluation fidelity"))
    if after_id is not None:
        where.append(Evaluation.id > after_id)
    return _page(session, Evaluation, where, [Evaluation.id], offset, limit)


def _claim_values(worker: str) -> dict[str, Any]:
    return {"state": EvalState.RUNNING.value, "claimed_by": worker, "heartbeat_at": utcnow(),
            "started_at": utcnow()}


def claim_evaluation(session: Session, evaluation_id: int, worker: str) -> Optional[Evaluation]:
    """Claim a pending evaluation for ``worker`` (pending -> running); None if not pending.

    One conditional ``UPDATE ... WHERE id = :id AND state = 'pending'``: of any number of
    concurrent callers exactly one gets the row, the others None.

    Raises
    ------
    NotFound
        No such evaluation ("Evaluation not found").
    """
    ids = _conditional_update(
        session, Evaluation, [Evaluation.id == evaluation_id, Evaluation.state == EvalState.PENDING.value],
        _claim_values(worker),
    )
    if not ids:
        get_evaluation(session, evaluation_id)
        return None
    return _reload(session, Evaluation, evaluation_id)


def claim_next_evaluation(session: Session, worker: str, *, fidelity: Optional[str] = None,
                          backend: Optional[str] = None, team_id: Optional[int] = None,
                          study_id: Optional[int] = None, scan: int = 20) -> Optional[Evaluation]:
    """Claim the oldest pending evaluation matching the filters; None when there is none.

    Candidates are read, then claimed one by one with :func:`claim_evaluation`'s conditional
    update until one succeeds, so concurrent workers never get the same row.

    Raises
    ------
    ValueError
        Unknown ``fidelity``.
    """
    where = [Evaluation.state == EvalState.PENDING.value]
    if fidelity is not None:
        where.append(Evaluation.fidelity == _one_of(fidelity, EvalFidelity, "evaluation fidelity"))
    if backend is not None:
        where.append(Evaluation.backend == backend)
    if team_id is not None:
        where.append(Evaluation.team_id == team_id)
    if study_id is not None:
        where.append(Evaluation.study_id == study_id)
    while True:
        candidates = session.scalars(select(Evaluation.id).where(*where).order_by(Evaluation.id).limit(scan)).all()
        if not candidates:
            return None
        for cid in candidates:
            if _conditional_update(session, Evaluation, [Evaluation.id == cid, Evaluation.state == EvalState.PENDING.value],
                                   _claim_values(worker)):
                return _reload(session, Evaluation, cid)


def heartbeat_evaluation(session: Session, evaluation_id: int, worker: str) -> bool:
    """Refresh the heartbeat of a running evaluation held by ``worker``.

    Returns False when ``worker`` no longer holds it (swept back to pending, or finished):
    the worker should stop; its result, if it still sends one, is accepted only while the
    evaluation is unfinished.
    """
    return bool(_conditional_update(
        session, Evaluation,
        [Evaluation.id == evaluation_id, Evaluation.state == EvalState.RUNNING.value, Evaluation.claimed_by == worker],
        {"heartbeat_at": utcnow()},
    ))


def put_evaluation_result(session: Session, evaluation_id: int, state: str, *,
                          metrics: Optional[Mapping[str, Any]] = None, artifacts: Optional[Mapping[str, Any]] = None,
                          reason: Optional[str] = None) -> bool:
    """Store the outcome of an evaluation once; True if stored, False if it was already finished.

    ``state`` is ``done`` (with ``metrics``) or ``failed`` (with a ``reason``: unstable
    simulation, NaN objective...). The write is conditional on the evaluation being pending
    or running, so a second "tell" (a redelivered task, a worker that lost its claim) changes
    nothing and is logged.

    Raises
    ------
    ValueError
        ``state`` is not ``done``/``failed``, or ``failed`` without a reason.
    NotFound
        No such evaluation ("Evaluation not found").
    """
    state = _one_of(state, EvalState, "evaluation state")
    if state not in _TERMINAL_EVAL:
        raise ValueError(f"a result is done or failed; got {state!r}")
    if state == EvalState.FAILED.value and not reason:
        raise ValueError("a failed evaluation needs a reason")
    ids = _conditional_update(
        session, Evaluation,
        [Evaluation.id == evaluation_id, Evaluation.state.in_([EvalState.PENDING.value, EvalState.RUNNING.value])],
        {"state": state, "metrics": None if metrics is None else dict(metrics),
         "artifacts": None if artifacts is None else dict(artifacts), "reason": reason, "finished_at": utcnow(),
         "claimed_by": None},
    )
    if ids:
        _reload(session, Evaluation, evaluation_id)
        return True
    row = get_evaluation(session, evaluation_id)
    logger.info("evaluation %s is already %s; second result ignored", evaluation_id, row.state)
    return False


def release_evaluation(session: Session, evaluation_id: int, worker: str) -> bool:
    """Give a running evaluation held by ``worker`` back (running -> pending, attempts kept):
    its work was cancelled, not lost. False if ``worker`` did not hold it."""
    return bool(_conditional_update(
        session, Evaluation,
        [Evaluation.id == evaluation_id, Evaluation.state == EvalState.RUNNING.value, Evaluation.claimed_by == worker],
        {"state": EvalState.PENDING.value, "claimed_by": None, "heartbeat_at": None, "started_at": None,
         "queued_at": None},
    ))


def retry_evaluation(session: Session, evaluation_id: int) -> bool:
    """Put a failed evaluation back to pending with attempts reset; False if it was not failed.

    Raises
    ------
    NotFound
        No such evaluation ("Evaluation not found").
    """
    ids = _conditional_update(
        session, Evaluation, [Evaluation.id == evaluation_id, Evaluation.state == EvalState.FAILED.value],
        {"state": EvalState.PENDING.value, "attempts": 0, "reason": None, "finished_at": None, "heartbeat_at": None},
    )
    if not ids:
        get_evaluation(session, evaluation_id)
        return False
    _reload(session, Evaluation, evaluation_id)
    return True


def sweep_stale_evaluations(session: Session, stale_after_s: float, max_attempts: int) -> SweepResult:
    """Put running evaluations whose heartbeat is older than ``stale_after_s`` back to pending.

    Each one's ``attempts`` grows by one; once that would exceed ``max_attempts`` it is marked
    ``failed`` with a ``reason`` instead. The age is measured on the database clock.

    Raises
    ------
    ValueError
        Negative ``stale_after_s`` or ``max_attempts``.
    """
    return _sweep(session, Evaluation, EvalState.RUNNING.value, EvalState.PENDING.value, EvalState.FAILED.value,
                  "reason", stale_after_s, max_attempts, {})
