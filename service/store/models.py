"""SQLAlchemy 2 models: one table per concept, shared by the API and the workers.

Tables
------
``teams``            a team; everything else belongs to one (directly or through a study)
``api_keys``         team API keys: HMAC-SHA256 of the key with the server's pepper, and a
                     display prefix; never the key itself
``datasets``         a named set of uploaded runs (``kind`` ``openfast`` for .outb/.out,
                     ``csv`` for CSV/Parquet tables)
``dataset_files``    one uploaded file: content-addressed artifact path, SHA-256, size,
                     channels used, samples, step, duration, mean wind
``dfsm_models``      a surrogate fit: spec, status, fit report, model artifact, fingerprint
``studies``          an optimization study: spec, status, progress, the persisted optimizer
                     state with ``state_version`` for optimistic locking, heartbeat, attempts
``iterations``       one trust-region iteration of a study, ``UNIQUE(study_id, index)``
``evaluations``      one LF/HF evaluation at a design point and load case, keyed by content:
                     ``UNIQUE(team_id, content_key)`` makes the HF cache team-shared and a
                     second insert a no-op; ``state`` pending/running/done/failed with claim,
                     heartbeat and attempts
``hf_requests``      a published request for external HF results (evaluation ids, bundle,
                     manifest; when answered, the accepted files); status pending ->
                     uploaded (results stored) -> done (the study consumed them)
``pareto_points``    the Pareto front of a multi-objective study, ``UNIQUE(study_id, label)``

Conventions
-----------
- Status columns are strings with a CHECK constraint (same on both databases; a new value is
  a migration). The allowed values are the ``str`` enums below.
- Timestamps are ``TIMESTAMP WITH TIME ZONE`` set by the database clock: ``created_at`` by
  the server default ``now()``, ``updated_at`` on every UPDATE and heartbeats/claims/finish
  times by :func:`~service.store.types.utcnow` in the statement itself.
- NaN and +/-inf are stored explicitly, identically on SQLite and PostgreSQL: float columns
  use :class:`~service.store.types.Real`, JSON columns :class:`~service.store.types.JSONValue`
  (``{"$float": "nan"}`` encoding); see :mod:`service.store.types`.
- Deleting a team deletes everything it owns; deleting a study deletes its iterations, HF
  requests and Pareto points but keeps its evaluations (``study_id`` set NULL): the cache
  outlives the study that paid for it.
- The schema is created and changed only by the Alembic migrations in ``migrations/``.
"""
from __future__ import annotations

import enum
from datetime import datetime
from typing import Any, Optional

from sqlalchemy import (
    BigInteger,
    Boolean,
    CheckConstraint,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    func,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from .types import JSONValue, Real, UTCDateTime, utcnow

__all__ = [
    "Base",
    "NAMING_CONVENTION",
    "DatasetKind",
    "ModelStatus",
    "StudyKind",
    "StudyFidelity",
    "StudyStatus",
    "EvalFidelity",
    "EvalState",
    "HFRequestStatus",
    "Team",
    "ApiKey",
    "Dataset",
    "DatasetFile",
    "DFSMModel",
    "Study",
    "Iteration",
    "Evaluation",
    "HFRequest",
    "ParetoPoint",
    "IdempotencyKey",
]

#: Constraint names are deterministic so that migrations can address them on both databases.
NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    """Declarative base of every table; ``Base.metadata`` is the migrations' target."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class DatasetKind(str, enum.Enum):
    OPENFAST = "openfast"  # .outb / .out
    CSV = "csv"  # .csv / .parquet tables


class ModelStatus(str, enum.Enum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


class StudyKind(str, enum.Enum):
    CONTROLLER = "controller"
    CCD = "ccd"


class StudyFidelity(str, enum.Enum):
    LOW = "low"
    HIGH = "high"
    MULTI = "multi"


class StudyStatus(str, enum.Enum):
    QUEUED = "queued"
    RUNNING = "running"
    AWAITING_HF = "awaiting_hf"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


class EvalFidelity(str, enum.Enum):
    LOW = "low"
    HIGH = "high"


class EvalState(str, enum.Enum):
    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


class HFRequestStatus(str, enum.Enum):
    PENDING = "pending"  # published, waiting for the upload of its OpenFAST outputs
    UPLOADED = "uploaded"  # the upload was accepted: its evaluation rows are written
    DONE = "done"  # the study's control step consumed the results


def _one_of(column: str, values: type[enum.Enum], name: Optional[str] = None) -> CheckConstraint:
    allowed = ", ".join(f"'{v.value}'" for v in values)
    return CheckConstraint(f"{column} IN ({allowed})", name=name or column)


def _created() -> Mapped[datetime]:
    return mapped_column(UTCDateTime(), nullable=False, server_default=func.now())


def _updated() -> Mapped[datetime]:
    return mapped_column(UTCDateTime(), nullable=False, server_default=func.now(), onupdate=utcnow())


def _team_fk() -> Mapped[int]:
    return mapped_column(ForeignKey("teams.id", ondelete="CASCADE"), nullable=False, index=True)


def _study_fk() -> Mapped[int]:
    return mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), nullable=False, index=True)


class Team(Base):
    __tablename__ = "teams"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), nullable=False, unique=True)
    created_at: Mapped[datetime] = _created()


class ApiKey(Base):
    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    team_id: Mapped[int] = _team_fk()
    #: HMAC-SHA256(pepper, key) in hex; the key itself is shown once and never stored.
    key_hash: Mapped[str] = mapped_column(String(64), nullable=False, unique=True)
    #: The first characters of the key, safe to display ("dfsm_ab12cd34").
    prefix: Mapped[str] = mapped_column(String(16), nullable=False)
    label: Mapped[Optional[str]] = mapped_column(String(100))
    created_at: Mapped[datetime] = _created()
    revoked_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())

    team: Mapped[Team] = relationship(lazy="joined")


class Dataset(Base):
    __tablename__ = "datasets"
    __table_args__ = (_one_of("kind", DatasetKind),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    team_id: Mapped[int] = _team_fk()
    name: Mapped[str] = mapped_column(String(200), nullable=False)
    kind: Mapped[str] = mapped_column(String(16), nullable=False)
    created_at: Mapped[datetime] = _created()

    files: Mapped[list["DatasetFile"]] = relationship(
        back_populates="dataset", cascade="all, delete-orphan", passive_deletes=True,
        order_by="DatasetFile.position", lazy="selectin",
    )


class DatasetFile(Base):
    __tablename__ = "dataset_files"
    __table_args__ = (UniqueConstraint("dataset_id", "position"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id", ondelete="CASCADE"), nullable=False, index=True)
    #: Order of the file in the upload (0-based).
    position: Mapped[int] = mapped_column(Integer, nullable=False)
    #: The client's file name (base name only).
    filename: Mapped[str] = mapped_column(String(255), nullable=False)
    #: ``outb``, ``out``, ``csv`` or ``parquet``.
    format: Mapped[str] = mapped_column(String(16), nullable=False)
    #: Path relative to the artifact folder: content-addressed, ``datasets/ab/abcd...ef.outb``.
    artifact_path: Mapped[str] = mapped_column(String(500), nullable=False)
    sha256: Mapped[str] = mapped_column(String(64), nullable=False, index=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger, nullable=False)
    #: Canonical signal -> channel (OpenFAST name or table column) found in the file.
    channels: Mapped[dict[str, Any]] = mapped_column(JSONValue(), nullable=False)
    n_samples: Mapped[int] = mapped_column(Integer, nullable=False)
    #: Sample step [s].
    dt: Mapped[float] = mapped_column(Real(), nullable=False)
    #: Time span [s].
    duration: Mapped[float] = mapped_column(Real(), nullable=False)
    #: Mean of the ``wind`` signal [m/s]; NULL when the file has no wind channel.
    mean_wind: Mapped[Optional[float]] = mapped_column(Real())

    dataset: Mapped[Dataset] = relationship(back_populates="files")


class DFSMModel(Base):
    __tablename__ = "dfsm_models"
    __table_args__ = (_one_of("status", ModelStatus),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    team_id: Mapped[int] = _team_fk()
    name: Mapped[str] = mapped_column(String(200), nullable=False)
    dataset_id: Mapped[Optional[int]] = mapped_column(ForeignKey("datasets.id", ondelete="SET NULL"), index=True)
    status: Mapped[str] = mapped_column(String(16), nullable=False, default=ModelStatus.QUEUED.value)
    spec: Mapped[dict[str, Any]] = mapped_column(JSONValue(), nullable=False)
    fit_report: Mapped[Optional[dict[str, Any]]] = mapped_column(JSONValue())
    #: Model file relative to the artifact folder.
    artifact_path: Mapped[Optional[str]] = mapped_column(String(500))
    fingerprint: Mapped[Optional[str]] = mapped_column(String(128))
    error: Mapped[Optional[str]] = mapped_column(Text)
    attempts: Mapped[int] = mapped_column(Integer, nullable=False, default=0, server_default="0")
    claimed_by: Mapped[Optional[str]] = mapped_column(String(200))
    heartbeat_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    started_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    finished_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    created_at: Mapped[datetime] = _created()
    updated_at: Mapped[datetime] = _updated()


class Study(Base):
    __tablename__ = "studies"
    __table_args__ = (
        _one_of("kind", StudyKind),
        _one_of("fidelity", StudyFidelity),
        _one_of("status", StudyStatus),
        Index(None, "status", "heartbeat_at"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    team_id: Mapped[int] = _team_fk()
    name: Mapped[str] = mapped_column(String(200), nullable=False)
    kind: Mapped[str] = mapped_column(String(16), nullable=False)
    fidelity: Mapped[str] = mapped_column(String(16), nullable=False)
    model_id: Mapped[Optional[int]] = mapped_column(ForeignKey("dfsm_models.id", ondelete="SET NULL"), index=True)
    spec: Mapped[dict[str, Any]] = mapped_column(JSONValue(), nullable=False)
    status: Mapped[str] = mapped_column(String(16), nullable=False, default=StudyStatus.QUEUED.value)
    progress: Mapped[dict[str, Any]] = mapped_column(JSONValue(), nullable=False, default=dict)
    #: The optimizer's JSON state after its last step (None before the first).
    optimizer_state: Mapped[Optional[dict[str, Any]]] = mapped_column(JSONValue())
    #: Incremented by every state save; a save names the version it read (optimistic locking).
    state_version: Mapped[int] = mapped_column(Integer, nullable=False, default=0, server_default="0")
    error: Mapped[Optional[str]] = mapped_column(Text)
    attempts: Mapped[int] = mapped_column(Integer, nullable=False, default=0, server_default="0")
    claimed_by: Mapped[Optional[str]] = mapped_column(String(200))
    heartbeat_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    started_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    finished_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    created_at: Mapped[datetime] = _created()
    updated_at: Mapped[datetime] = _updated()


class Iteration(Base):
    __tablename__ = "iterations"
    __table_args__ = (UniqueConstraint("study_id", "index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = _study_fk()
    #: 0-based iteration number within the study.
    index: Mapped[int] = mapped_column(Integer, nullable=False)
    #: Trust-region center (design point, in the problem's variables).
    center: Mapped[Any] = mapped_column(JSONValue(), nullable=False)
    radius: Mapped[float] = mapped_column(Real(), nullable=False)
    #: Actual / predicted reduction; may be NaN or inf, stored as such.
    ratio: Mapped[Optional[float]] = mapped_column(Real())
    accepted: Mapped[bool] = mapped_column(Boolean, nullable=False, default=False)
    merit: Mapped[Optional[float]] = mapped_column(Real())
    payload: Mapped[dict[str, Any]] = mapped_column(JSONValue(), nullable=False, default=dict)
    created_at: Mapped[datetime] = _created()


class Evaluation(Base):
    __tablename__ = "evaluations"
    __table_args__ = (
        UniqueConstraint("team_id", "content_key"),
        _one_of("fidelity", EvalFidelity),
        _one_of("state", EvalState),
        Index(None, "state", "heartbeat_at"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    team_id: Mapped[int] = _team_fk()
    #: The study that first asked for it; NULL when that study is gone (the result stays).
    study_id: Mapped[Optional[int]] = mapped_column(ForeignKey("studies.id", ondelete="SET NULL"), index=True)
    fidelity: Mapped[str] = mapped_column(String(16), nullable=False)
    design_point: Mapped[Any] = mapped_column(JSONValue(), nullable=False)
    load_case: Mapped[Any] = mapped_column(JSONValue(), nullable=False)
    backend: Mapped[str] = mapped_column(String(64), nullable=False)
    backend_version: Mapped[str] = mapped_column(String(64), nullable=False)
    #: SHA-256 of what determines the result (dfsm_core.optimize.cache.cache_key).
    content_key: Mapped[str] = mapped_column(String(64), nullable=False)
    state: Mapped[str] = mapped_column(String(16), nullable=False, default=EvalState.PENDING.value)
    #: Times the work was lost (stale heartbeat) and put back; failed past the cap.
    attempts: Mapped[int] = mapped_column(Integer, nullable=False, default=0, server_default="0")
    #: Why it failed (unstable simulation, NaN objective, worker lost too often).
    reason: Mapped[Optional[str]] = mapped_column(Text)
    metrics: Mapped[Optional[dict[str, Any]]] = mapped_column(JSONValue())
    #: Artifact paths (relative to the artifact folder) by role, e.g. {"outb": "..."}.
    artifacts: Mapped[Optional[dict[str, Any]]] = mapped_column(JSONValue())
    claimed_by: Mapped[Optional[str]] = mapped_column(String(200))
    heartbeat_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    #: When an HF task for the row was last sent to the queue (cleared when a task takes it):
    #: the team's queued HF tasks are counted from it (DFSM_TEAM_MAX_QUEUED_HF).
    queued_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    started_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    finished_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    created_at: Mapped[datetime] = _created()
    updated_at: Mapped[datetime] = _updated()


class HFRequest(Base):
    __tablename__ = "hf_requests"
    __table_args__ = (_one_of("status", HFRequestStatus),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = _study_fk()
    evaluation_ids: Mapped[list[int]] = mapped_column(JSONValue(), nullable=False)
    status: Mapped[str] = mapped_column(String(16), nullable=False, default=HFRequestStatus.PENDING.value)
    #: Downloadable deck bundle, relative to the artifact folder.
    bundle_path: Mapped[Optional[str]] = mapped_column(String(500))
    #: The bundle's ``manifest.json`` (what to simulate, the file expected per case).
    manifest: Mapped[Optional[dict[str, Any]]] = mapped_column(JSONValue())
    #: The accepted files of the upload: name, case, evaluation, SHA-256, size, artifact path.
    uploads: Mapped[Optional[list[Any]]] = mapped_column(JSONValue())
    uploaded_at: Mapped[Optional[datetime]] = mapped_column(UTCDateTime())
    created_at: Mapped[datetime] = _created()
    updated_at: Mapped[datetime] = _updated()


class ParetoPoint(Base):
    __tablename__ = "pareto_points"
    __table_args__ = (UniqueConstraint("study_id", "label"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = _study_fk()
    label: Mapped[str] = mapped_column(String(100), nullable=False)
    x: Mapped[Any] = mapped_column(JSONValue(), nullable=False)
    objectives: Mapped[Any] = mapped_column(JSONValue(), nullable=False)
    created_at: Mapped[datetime] = _created()


class IdempotencyKey(Base):
    """An ``Idempotency-Key`` a team sent with a creating request, and what it created.

    ``UNIQUE(team_id, scope, key)``: a retry with the same key finds the row and gets the
    resource it names (``resource_id``) instead of a second one; ``request_hash`` (SHA-256 of
    the request) tells a retry from a different request reusing the key (refused).
    """

    __tablename__ = "idempotency_keys"
    __table_args__ = (UniqueConstraint("team_id", "scope", "key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    team_id: Mapped[int] = _team_fk()
    #: Which operation: ``studies``, ``models``, ``datasets``, ``hf_results``.
    scope: Mapped[str] = mapped_column(String(32), nullable=False)
    key: Mapped[str] = mapped_column(String(200), nullable=False)
    request_hash: Mapped[str] = mapped_column(String(64), nullable=False)
    resource_id: Mapped[int] = mapped_column(Integer, nullable=False)
    created_at: Mapped[datetime] = _created()
