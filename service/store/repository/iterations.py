"""The repository of iterations of a study (:mod:`service.store.repository`)."""
from __future__ import annotations

import logging
from typing import Any, Mapping, Optional

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..models import Iteration
from ._base import NotFound, _SQL_ITERATIONS, _SQL_TEAM_STUDY_ID, _check_id, _insert_ignore, _page_args, _page_count
from .studies import get_study

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- iterations
def append_iteration(session: Session, study_id: int, index: int, *, center: Any, radius: float,
                     ratio: Optional[float] = None, accepted: bool = False, merit: Optional[float] = None,
                     payload: Optional[Mapping[str, Any]] = None) -> tuple[Iteration, bool]:
    """Record iteration ``index`` of a study once; return ``(row, created)``.

    A second append of the same index keeps the first row and returns it with
    ``created=False`` (logged), so a re-run step never duplicates or rewrites history.

    Raises
    ------
    NotFound
        No such study ("Study not found").
    ValueError
        Negative ``index``.
    """
    if index < 0:
        raise ValueError(f"iteration index must be >= 0; got {index}")
    get_study(session, study_id)
    created = _insert_ignore(
        session, Iteration,
        {"study_id": study_id, "index": int(index), "center": center, "radius": radius, "ratio": ratio,
         "accepted": bool(accepted), "merit": merit, "payload": dict(payload or {})},
        ["study_id", "index"],
    )
    row = session.scalar(
        select(Iteration).where(Iteration.study_id == study_id, Iteration.index == index)
        .execution_options(populate_existing=True)
    )
    if not created:
        logger.info("study %s iteration %s already recorded; kept the first", study_id, index)
    return row, created  # type: ignore[return-value]


def _check_study_team(session: Session, study_id: int, team_id: Optional[int]) -> None:
    """Raise :class:`NotFound` unless the study exists and is the team's (reads its id only)."""
    _check_id(study_id, "Study not found")
    if team_id is not None and session.scalar(_SQL_TEAM_STUDY_ID, {"study_id": study_id, "team_id": team_id}) is None:
        raise NotFound("Study not found")


def list_iterations(session: Session, study_id: int, *, team_id: Optional[int] = None, after: Optional[int] = None,
                    offset: int = 0, limit: int = 100) -> tuple[list[Iteration], int]:
    """A study's iterations by index (only those with index > ``after`` when given) and their count.

    Raises
    ------
    NotFound
        With ``team_id``: the study is missing or another team's ("Study not found").
    ValueError
        Bad paging.
    """
    offset, limit = _page_args(offset, limit)
    _check_study_team(session, study_id, team_id)
    rows_sql, count_sql = _SQL_ITERATIONS[after is not None]
    params: dict[str, Any] = {"study_id": study_id} if after is None else {"study_id": study_id, "after": after}
    rows = list(session.scalars(rows_sql, {**params, "offset": offset, "limit": limit}).all())
    return rows, _page_count(rows, offset, limit, lambda: session.scalar(count_sql, params))
