"""The repository of HF requests (:mod:`service.store.repository`)."""
from __future__ import annotations

import logging
from typing import Any, Iterable, Mapping, Optional, Sequence

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from ..models import Evaluation, HFRequest, HFRequestStatus, Study
from ..types import utcnow
from ._base import Conflict, NotFound, _check_id, _conditional_update, _one_of, _page, _reload
from .iterations import _check_study_team
from .studies import get_study

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- HF requests
def create_hf_request(session: Session, study_id: int, evaluation_ids: Sequence[int],
                      bundle_path: Optional[str] = None) -> HFRequest:
    """Publish a request for external HF results of these evaluations (status ``pending``).

    Raises
    ------
    NotFound
        No such study ("Study not found"), or an evaluation id that is not the study team's
        ("Evaluation not found").
    """
    study = get_study(session, study_id)
    ids = [int(i) for i in evaluation_ids]
    if ids:
        found = set(session.scalars(select(Evaluation.id).where(Evaluation.id.in_(ids),
                                                                Evaluation.team_id == study.team_id)))
        if set(ids) - found:
            raise NotFound("Evaluation not found")
    row = HFRequest(study_id=study_id, evaluation_ids=ids, bundle_path=bundle_path, status=HFRequestStatus.PENDING.value)
    session.add(row)
    session.flush()
    return row


def get_hf_request(session: Session, request_id: int, team_id: Optional[int] = None) -> HFRequest:
    """An HF request by id; with ``team_id`` only one of the team's studies'.

    Raises
    ------
    NotFound
        Missing, or another team's ("HF request not found").
    """
    _check_id(request_id, "HF request not found")
    stmt: Select = select(HFRequest).where(HFRequest.id == request_id)
    if team_id is not None:
        stmt = stmt.join(Study, Study.id == HFRequest.study_id).where(Study.team_id == team_id)
    row = session.scalar(stmt)
    if row is None:
        raise NotFound("HF request not found")
    return row


def list_hf_requests(session: Session, study_id: int, *, team_id: Optional[int] = None, status: Optional[str] = None,
                     offset: int = 0, limit: int = 100) -> tuple[list[HFRequest], int]:
    """A study's HF requests by id.

    Raises
    ------
    NotFound
        With ``team_id``: the study is missing or another team's ("Study not found").
    ValueError
        Unknown ``status`` or bad paging.
    """
    _check_study_team(session, study_id, team_id)
    where = [HFRequest.study_id == study_id]
    if status is not None:
        where.append(HFRequest.status == _one_of(status, HFRequestStatus, "HF request status"))
    return _page(session, HFRequest, where, [HFRequest.id], offset, limit)


def list_team_hf_requests(session: Session, team_id: int, *, status: Optional[str] = None,
                          study_id: Optional[int] = None, offset: int = 0,
                          limit: int = 100) -> tuple[list[HFRequest], int]:
    """The team's HF requests by id (optionally of one study, in one status) and their count.

    Raises
    ------
    NotFound
        ``study_id`` is missing or another team's ("Study not found").
    ValueError
        Unknown ``status`` or bad paging.
    """
    if study_id is not None:
        get_study(session, study_id, team_id=team_id)
    where = [HFRequest.study_id.in_(select(Study.id).where(Study.team_id == team_id))]
    if study_id is not None:
        where.append(HFRequest.study_id == study_id)
    if status is not None:
        where.append(HFRequest.status == _one_of(status, HFRequestStatus, "HF request status"))
    return _page(session, HFRequest, where, [HFRequest.id], offset, limit)


def attach_hf_bundle(session: Session, request_id: int, bundle_path: str, manifest: Mapping[str, Any]) -> HFRequest:
    """Record the bundle (artifact path) and manifest of a request.

    Raises
    ------
    NotFound
        No such request ("HF request not found").
    """
    row = get_hf_request(session, request_id)
    row.bundle_path = bundle_path
    row.manifest = dict(manifest)
    session.flush()
    return row


def answer_hf_request(session: Session, request_id: int, uploads: Sequence[Mapping[str, Any]]) -> HFRequest:
    """Mark a pending request answered (``pending`` -> ``uploaded``) with its accepted files.

    One conditional ``UPDATE ... WHERE status = 'pending'``: of two concurrent uploads one
    wins, the other gets :class:`Conflict` (and must store nothing).

    Raises
    ------
    NotFound
        No such request ("HF request not found").
    Conflict
        The request is not pending any more (already answered).
    """
    ids = _conditional_update(
        session, HFRequest, [HFRequest.id == request_id, HFRequest.status == HFRequestStatus.PENDING.value],
        {"status": HFRequestStatus.UPLOADED.value, "uploads": [dict(u) for u in uploads], "uploaded_at": utcnow()},
    )
    if not ids:
        get_hf_request(session, request_id)  # NotFound
        # the status as committed now (the session may hold the row as it read it, still pending)
        status = session.scalar(select(HFRequest.status).where(HFRequest.id == request_id)
                                .execution_options(populate_existing=True))
        if status == HFRequestStatus.PENDING.value:  # pragma: no cover - the winner rolled back meanwhile
            raise Conflict(f"HF request {request_id} was being answered by another upload at the same time; "
                           "nothing was changed: send it again")
        raise Conflict(f"HF request {request_id} is already answered (status {status}), by another upload that "
                       "arrived first: its results are stored; nothing was changed")
    return _reload(session, HFRequest, request_id)  # type: ignore[return-value]


def set_hf_request_status(session: Session, request_id: int, status: str, *,
                          expected: Optional[Iterable[str]] = None, bundle_path: Optional[str] = None) -> bool:
    """Conditionally change an HF request's status (from ``expected``, default any); True if changed.

    Raises
    ------
    ValueError
        Unknown status.
    NotFound
        No such request ("HF request not found").
    """
    status = _one_of(status, HFRequestStatus, "HF request status")
    where = [HFRequest.id == request_id]
    if expected is not None:
        where.append(HFRequest.status.in_([_one_of(s, HFRequestStatus, "HF request status") for s in expected]))
    values: dict[str, Any] = {"status": status}
    if bundle_path is not None:
        values["bundle_path"] = bundle_path
    if _conditional_update(session, HFRequest, where, values):
        _reload(session, HFRequest, request_id)
        return True
    get_hf_request(session, request_id)
    return False
