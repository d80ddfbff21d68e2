"""The repository of errors, helpers, shared statements and the sweep of stale claims (:mod:`service.store.repository`)."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any, Mapping, Optional, Sequence, TypeVar

from sqlalchemy import bindparam, func, or_, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session, defer

from ..models import ApiKey, Base, EvalState, Iteration, Study, StudyStatus, Team
from ..types import utcnow


logger = logging.getLogger(__name__)


logger = logging.getLogger(__name__)

M = TypeVar("M", bound=Base)

#: Study statuses after which nothing runs any more.
TERMINAL_STUDY_STATUSES = frozenset({StudyStatus.DONE.value, StudyStatus.FAILED.value, StudyStatus.CANCELLED.value})
_TERMINAL_EVAL = (EvalState.DONE.value, EvalState.FAILED.value)
MAX_PAGE = 1000
#: Loader option of the API's study reads: the optimizer state stays unread until accessed.
_NO_STATE = (defer(Study.optimizer_state),)

# The statements of the reads every API request or poll makes, built once with bound
# parameters: building a SELECT and computing its cache key each time cost about as much as
# running it (0.1-0.3 ms of a 1-2 ms request).
#: The team of a presented, unrevoked key (by its HMAC; ``key_hash`` is UNIQUE).
_SQL_KEY_TEAM = (select(Team).join(ApiKey, ApiKey.team_id == Team.id)
                 .where(ApiKey.key_hash == bindparam("key_hash"), ApiKey.revoked_at.is_(None)))
_SQL_STUDY = select(Study).where(Study.id == bindparam("study_id"))
_SQL_TEAM_STUDY = _SQL_STUDY.where(Study.team_id == bindparam("team_id"))
#: ``get_study`` by (team given, with optimizer state).
_SQL_GET_STUDY = {(False, True): _SQL_STUDY, (True, True): _SQL_TEAM_STUDY,
                  (False, False): _SQL_STUDY.options(*_NO_STATE), (True, False): _SQL_TEAM_STUDY.options(*_NO_STATE)}
_SQL_TEAM_STUDY_ID = select(Study.id).where(Study.id == bindparam("study_id"), Study.team_id == bindparam("team_id"))
_ITERATIONS = [Iteration.study_id == bindparam("study_id")]
_ITERATIONS_AFTER = _ITERATIONS + [Iteration.index > bindparam("after")]
#: ``list_iterations`` (rows, count) by whether ``after`` is given.
_SQL_ITERATIONS = {
    after: (select(Iteration).where(*where).order_by(Iteration.index)
            .offset(bindparam("offset")).limit(bindparam("limit")),
            select(func.count()).select_from(Iteration).where(*where))
    for after, where in ((False, _ITERATIONS), (True, _ITERATIONS_AFTER))
}




# --------------------------------------------------------------------------- errors
class RepositoryError(Exception):
    """Base class of the errors raised by this module."""


class NotFound(RepositoryError, LookupError):
    """No such row for this caller (missing, or another team's); ``detail`` is the HTTP detail."""

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


#: The range of the id columns (32-bit ``INTEGER``): an id outside it names no row, and is
#: never sent to the database (PostgreSQL would refuse it with an error, not an empty result).
ID_MIN, ID_MAX = 1, 2**31 - 1


def _check_id(value: Any, detail: str) -> int:
    """``value`` as an id, or :class:`NotFound` (``detail``) when it cannot name a row."""
    import operator

    try:
        v = operator.index(value)
    except TypeError:
        raise NotFound(detail) from None
    if isinstance(value, bool) or not ID_MIN <= v <= ID_MAX:
        raise NotFound(detail)
    return v


class Conflict(RepositoryError):
    """The change conflicts with the stored state (duplicate name, wrong status)."""


class StaleVersion(Conflict):
    """An optimistic-locking save named a ``state_version`` that is no longer current."""

    def __init__(self, study_id: int, expected: int, current: int):
        super().__init__(
            f"study {study_id}: the optimizer state is at version {current}, the save expected version "
            f"{expected}; another worker advanced the study: reload the state and step again"
        )
        self.study_id, self.expected, self.current = study_id, expected, current


class InvalidKey(RepositoryError):
    """The API key is unknown, malformed or revoked."""


# --------------------------------------------------------------------------- helpers
def _one_of(value: Any, allowed: type, what: str) -> str:
    v = getattr(value, "value", value)
    values = [e.value for e in allowed]
    if v not in values:
        raise ValueError(f"{what} must be one of {', '.join(values)}; got {v!r}")
    return v


def _page_args(offset: int, limit: int) -> tuple[int, int]:
    if offset < 0:
        raise ValueError(f"offset must be >= 0; got {offset}")
    if not 1 <= limit <= MAX_PAGE:
        raise ValueError(f"limit must be between 1 and {MAX_PAGE}; got {limit}")
    return offset, limit


def _page(session: Session, model: type[M], where: Sequence[Any], order: Sequence[Any],
          offset: int, limit: int, options: Sequence[Any] = ()) -> tuple[list[M], int]:
    """One page of ``model`` rows and the number of rows matching ``where`` (all pages)."""
    offset, limit = _page_args(offset, limit)
    rows = list(session.scalars(select(model).where(*where).order_by(*order).offset(offset).limit(limit)
                                .options(*options)).all())
    return rows, _page_count(rows, offset, limit,
                             lambda: session.scalar(select(func.count()).select_from(model).where(*where)))


def _page_count(rows: Sequence[Any], offset: int, limit: int, count: Any) -> int:
    """The number of matching rows (all pages) of a page of ``rows``; ``count()`` runs the COUNT.

    The ``COUNT`` is only run when the page does not tell it: a page shorter than ``limit``
    that has rows, or an empty first page, ends the result, so the count is ``offset`` plus
    its length (a poll with ``?after=`` that finds nothing new costs one query, not two).
    """
    if 0 < len(rows) < limit or (not rows and offset == 0):
        return offset + len(rows)
    return int(count() or 0)


def _insert_ignore(session: Session, model: type[Base], values: Mapping[str, Any], keys: Sequence[str]) -> bool:
    """``INSERT ... ON CONFLICT (keys) DO NOTHING``; True if a row was inserted."""
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        stmt = postgresql.insert(model).values(**values).on_conflict_do_nothing(index_elements=list(keys))
    elif dialect == "sqlite":
        stmt = sqlite.insert(model).values(**values).on_conflict_do_nothing(index_elements=list(keys))
    else:  # pragma: no cover - only SQLite and PostgreSQL are supported
        raise RepositoryError(f"unsupported database dialect {dialect!r}")
    result = session.execute(stmt.returning(model.id))  # type: ignore[attr-defined]
    return result.first() is not None


def _conditional_update(session: Session, model: type[M], where: Sequence[Any], values: Mapping[str, Any]) -> list[int]:
    """One ``UPDATE ... WHERE ... RETURNING id``; the ids of the rows it changed."""
    stmt = (
        update(model).where(*where).values(**values).returning(model.id)  # type: ignore[attr-defined]
        .execution_options(synchronize_session=False)
    )
    ids = [row[0] for row in session.execute(stmt)]
    return ids


def _reload(session: Session, model: type[M], id_: int) -> Optional[M]:
    return session.get(model, id_, populate_existing=True)


def db_now(session: Session) -> datetime:
    """The database clock (aware UTC datetime)."""
    return session.execute(select(utcnow())).scalar_one()


# --------------------------------------------------------------------------- sweeping stale work
@dataclass
class SweepResult:
    """Ids the sweeper put back to pending/queued and ids it failed for good."""

    requeued: list[int] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)


def _sweep(session: Session, model: Any, running: str, back_to: str, failed: str, reason_col: str,
           stale_after_s: float, max_attempts: int, extra: Mapping[str, Any]) -> SweepResult:
    if stale_after_s < 0:
        raise ValueError(f"stale_after_s must be >= 0; got {stale_after_s}")
    if max_attempts < 0:
        raise ValueError(f"max_attempts must be >= 0; got {max_attempts}")
    cutoff = db_now(session) - timedelta(seconds=stale_after_s)
    status_col = model.state if hasattr(model, "state") else model.status
    stale = [status_col == running, or_(model.heartbeat_at.is_(None), model.heartbeat_at < cutoff)]
    reason = (f"worker lost: no heartbeat for more than {stale_after_s:g} s, and the work was already "
              f"retried {max_attempts} time(s) (cap reached)")
    status_key = status_col.key
    failed_ids = _conditional_update(
        session, model, stale + [model.attempts + 1 > max_attempts],
        {status_key: failed, "attempts": model.attempts + 1, reason_col: reason, "claimed_by": None,
         "finished_at": utcnow()},
    )
    requeued_ids = _conditional_update(
        session, model, stale + [model.attempts + 1 <= max_attempts],
        {status_key: back_to, "attempts": model.attempts + 1, "claimed_by": None, "heartbeat_at": None, **extra},
    )
    result = SweepResult(requeued=sorted(requeued_ids), failed=sorted(failed_ids))
    if failed_ids or requeued_ids:
        logger.warning("%s sweeper: requeued %s, failed %s (no heartbeat for %g s)",
                       model.__tablename__, result.requeued, result.failed, stale_after_s)
    return result
