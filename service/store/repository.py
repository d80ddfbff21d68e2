"""The storage contract of the service: id-based functions over a SQLAlchemy ``Session``.

Every function runs inside the caller's transaction and does not commit (use
:func:`service.store.session.session_scope` or the API's request session). Claims and other
conditional changes take effect, and release their locks, at that commit: commit promptly.

Rules that hold everywhere:

- A team-scoped read (``team_id`` given) raises :class:`NotFound` for an id that does not
  exist *and* for an id that belongs to another team; the two are indistinguishable. The
  exception's :attr:`NotFound.detail` is the fixed HTTP detail (``"Dataset not found"``).
- State changes that can race are single conditional statements (``UPDATE ... WHERE
  state = 'pending'`` with ``RETURNING``): two workers never both win a claim, a stale
  optimizer state is never saved over a newer one (:class:`StaleVersion`), and repeating a
  write that already happened is a logged no-op that returns ``False`` (or the existing row).
- Idempotency keys are uniqueness constraints: ``UNIQUE(team_id, content_key)`` for
  evaluations (a second insert returns the existing row), ``UNIQUE(study_id, index)`` for
  iterations, ``UNIQUE(study_id, label)`` for Pareto points. Inserts use ``INSERT ... ON
  CONFLICT DO NOTHING`` (SQLite and PostgreSQL), so a duplicate never aborts the transaction.
- Time comes from the database clock (:func:`service.store.types.utcnow`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any, Iterable, Mapping, Optional, Sequence, TypeVar

from sqlalchemy import Select, bindparam, func, or_, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session, defer

from .auth import generate_api_key, hash_api_key, key_prefix, looks_like_key
from .models import (
    ApiKey,
    Base,
    Dataset,
    DatasetFile,
    DatasetKind,
    DFSMModel,
    EvalFidelity,
    EvalState,
    Evaluation,
    HFRequest,
    HFRequestStatus,
    Iteration,
    ModelStatus,
    ParetoPoint,
    Study,
    StudyFidelity,
    StudyKind,
    StudyStatus,
    Team,
)
from .types import utcnow

__all__ = [
    # errors
    "RepositoryError", "NotFound", "Conflict", "StaleVersion", "InvalidKey",
    # value objects
    "NewDatasetFile", "SweepResult", "TERMINAL_STUDY_STATUSES",
    # clock
    "db_now",
    # teams and keys
    "create_team", "get_team", "get_team_by_name", "list_teams", "create_api_key", "list_api_keys",
    "revoke_api_key", "authenticate_key",
    # datasets
    "create_dataset", "get_dataset", "list_datasets",
    # models
    "create_model", "get_model", "list_models", "claim_model", "heartbeat_model", "finish_model",
    # studies
    "create_study", "get_study", "list_studies", "claim_study", "heartbeat_study", "set_study_status",
    "request_cancel", "save_optimizer_state", "sweep_stale_studies",
    # iterations
    "append_iteration", "list_iterations",
    # evaluations
    "get_or_create_evaluation", "get_evaluation", "find_evaluation", "list_evaluations",
    "claim_evaluation", "claim_next_evaluation", "heartbeat_evaluation", "put_evaluation_result",
    "retry_evaluation", "sweep_stale_evaluations",
    # HF requests
    "create_hf_request", "get_hf_request", "list_hf_requests", "list_team_hf_requests", "set_hf_request_status",
    "attach_hf_bundle", "answer_hf_request",
    # Pareto
    "replace_pareto_points", "list_pareto_points",
]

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


# --------------------------------------------------------------------------- teams and keys
def create_team(session: Session, name: str) -> Team:
    """Create a team.

    Raises
    ------
    ValueError
        ``name`` is empty or longer than 100 characters.
    Conflict
        A team with this name exists.
    """
    name = (name or "").strip()
    if not 1 <= len(name) <= 100:
        raise ValueError(f"team name must have 1 to 100 characters; got {len(name)}")
    if session.scalar(select(Team.id).where(Team.name == name)) is not None:
        raise Conflict(f"a team named {name!r} already exists")
    team = Team(name=name)
    session.add(team)
    session.flush()
    return team


def get_team(session: Session, team_id: int) -> Team:
    """The team with this id. Raises :class:`NotFound` ("Team not found")."""
    team = session.get(Team, team_id)
    if team is None:
        raise NotFound("Team not found")
    return team


def get_team_by_name(session: Session, name: str) -> Team:
    """The team with this name. Raises :class:`NotFound` ("Team not found")."""
    team = session.scalar(select(Team).where(Team.name == name.strip()))
    if team is None:
        raise NotFound("Team not found")
    return team


def list_teams(session: Session) -> list[Team]:
    """Every team, by id (an administrator's view; nothing else is team-crossing)."""
    return list(session.scalars(select(Team).order_by(Team.id)))


def create_api_key(session: Session, team_id: int, pepper: bytes, label: Optional[str] = None) -> tuple[ApiKey, str]:
    """Issue a new key for a team; return the row and the key (shown once, never stored).

    Raises
    ------
    NotFound
        No such team ("Team not found").
    """
    get_team(session, team_id)
    key = generate_api_key()
    row = ApiKey(team_id=team_id, key_hash=hash_api_key(key, pepper), prefix=key_prefix(key), label=label)
    session.add(row)
    session.flush()
    return row, key


def list_api_keys(session: Session, team_id: int) -> list[ApiKey]:
    """The team's keys (hashes and prefixes only), oldest first."""
    return list(session.scalars(select(ApiKey).where(ApiKey.team_id == team_id).order_by(ApiKey.id)))


def revoke_api_key(session: Session, team_id: int, key_id: int) -> ApiKey:
    """Revoke one of the team's keys (idempotent: revoking again keeps the first time).

    Raises
    ------
    NotFound
        No such key in this team ("API key not found").
    """
    _check_id(key_id, "API key not found")
    row = session.scalar(select(ApiKey).where(ApiKey.id == key_id, ApiKey.team_id == team_id))
    if row is None:
        raise NotFound("API key not found")
    _conditional_update(session, ApiKey, [ApiKey.id == key_id, ApiKey.revoked_at.is_(None)], {"revoked_at": utcnow()})
    return _reload(session, ApiKey, key_id)  # type: ignore[return-value]


def authenticate_key(session: Session, key: str, pepper: bytes) -> Team:
    """The team a presented API key belongs to.

    Raises
    ------
    InvalidKey
        Malformed, unknown or revoked key (one exception for all three, on purpose).
    """
    if not key or not looks_like_key(key):
        raise InvalidKey("malformed API key")
    team = session.scalar(_SQL_KEY_TEAM, {"key_hash": hash_api_key(key, pepper)})
    if team is None:
        raise InvalidKey("unknown or revoked API key")
    return team


# --------------------------------------------------------------------------- datasets
@dataclass(frozen=True)
class NewDatasetFile:
    """What :func:`create_dataset` stores for one validated, already stored file."""

    filename: str
    format: str
    artifact_path: str
    sha256: str
    size_bytes: int
    channels: dict[str, Any]
    n_samples: int
    dt: float
    duration: float
    mean_wind: Optional[float]


def create_dataset(session: Session, team_id: int, name: str, kind: str, files: Sequence[NewDatasetFile]) -> Dataset:
    """Insert a dataset and its file rows (positions in the order given).

    Raises
    ------
    ValueError
        Empty ``name`` or ``files``, or an unknown ``kind``.
    NotFound
        No such team ("Team not found").
    """
    kind = _one_of(kind, DatasetKind, "dataset kind")
    name = (name or "").strip()
    if not 1 <= len(name) <= 200:
        raise ValueError(f"dataset name must have 1 to 200 characters; got {len(name)}")
    if not files:
        raise ValueError("a dataset needs at least one file")
    get_team(session, team_id)
    ds = Dataset(team_id=team_id, name=name, kind=kind)
    ds.files = [
        DatasetFile(position=i, filename=f.filename, format=f.format, artifact_path=f.artifact_path, sha256=f.sha256,
                    size_bytes=f.size_bytes, channels=dict(f.channels), n_samples=f.n_samples, dt=f.dt,
                    duration=f.duration, mean_wind=f.mean_wind)
        for i, f in enumerate(files)
    ]
    session.add(ds)
    session.flush()
    return ds


def get_dataset(session: Session, team_id: int, dataset_id: int) -> Dataset:
    """One of the team's datasets, with its files.

    Raises
    ------
    NotFound
        Missing, or another team's ("Dataset not found").
    """
    _check_id(dataset_id, "Dataset not found")
    ds = session.scalar(select(Dataset).where(Dataset.id == dataset_id, Dataset.team_id == team_id))
    if ds is None:
        raise NotFound("Dataset not found")
    return ds


def list_datasets(session: Session, team_id: int, offset: int = 0, limit: int = 100) -> tuple[list[Dataset], int]:
    """The team's datasets, newest first, and their total count.

    Raises
    ------
    ValueError
        ``offset`` < 0 or ``limit`` outside 1..1000.
    """
    return _page(session, Dataset, [Dataset.team_id == team_id], [Dataset.id.desc()], offset, limit)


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


def sweep_stale_studies(session: Session, stale_after_s: float, max_attempts: int) -> SweepResult:
    """As :func:`sweep_stale_evaluations` for running studies (back to ``queued``, or ``failed``
    with ``error`` set). Raises ``ValueError`` for negative arguments."""
    return _sweep(session, Study, StudyStatus.RUNNING.value, StudyStatus.QUEUED.value, StudyStatus.FAILED.value,
                  "error", stale_after_s, max_attempts, {})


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


# --------------------------------------------------------------------------- Pareto front
def replace_pareto_points(session: Session, study_id: int, points: Iterable[Mapping[str, Any]]) -> list[ParetoPoint]:
    """Replace a study's Pareto front with ``points`` (each ``label``, ``x``, ``objectives``).

    Raises
    ------
    NotFound
        No such study ("Study not found").
    ValueError
        A point without a label, or two points with the same label.
    """
    get_study(session, study_id)
    pts = [dict(p) for p in points]
    labels = [str(p.get("label") or "") for p in pts]
    if any(not lab for lab in labels):
        raise ValueError("every Pareto point needs a label")
    if len(set(labels)) != len(labels):
        raise ValueError("Pareto point labels must be unique within a study")
    session.execute(ParetoPoint.__table__.delete().where(ParetoPoint.study_id == study_id))
    rows = [ParetoPoint(study_id=study_id, label=lab, x=p["x"], objectives=p["objectives"]) for lab, p in zip(labels, pts)]
    session.add_all(rows)
    session.flush()
    return rows


def list_pareto_points(session: Session, study_id: int, team_id: Optional[int] = None) -> list[ParetoPoint]:
    """A study's Pareto points by id.

    Raises
    ------
    NotFound
        With ``team_id``: the study is missing or another team's ("Study not found").
    """
    _check_study_team(session, study_id, team_id)
    return list(session.scalars(select(ParetoPoint).where(ParetoPoint.study_id == study_id).order_by(ParetoPoint.id)))


# --------------------------------------------------------------------------- DFSM model fits (sweeper)
def sweep_stale_models(session: Session, stale_after_s: float, max_attempts: int) -> SweepResult:
    """As :func:`sweep_stale_evaluations` for running model fits (back to ``queued``, or
    ``failed`` with ``error`` set). Raises ``ValueError`` for negative arguments."""
    return _sweep(session, DFSMModel, ModelStatus.RUNNING.value, ModelStatus.QUEUED.value, ModelStatus.FAILED.value,
                  "error", stale_after_s, max_attempts, {})


__all__.append("sweep_stale_models")
